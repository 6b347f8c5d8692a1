//! Image preprocessing for the encoder: centre square crop, bilinear resize (antialiased when shrinking,
//! like torchvision's Resize on PIL images), scaling to [0, 1] and ImageNet normalisation.

use crate::error::FileError;
use crate::units::Degrees;
use candle_core::{Device, Tensor};
use image::{imageops, DynamicImage, Rgb32FImage};
use std::path::Path;

/// ImageNet channel means.
pub const MEAN: [f32; 3] = [0.485, 0.456, 0.406];
/// ImageNet channel standard deviations.
pub const STD: [f32; 3] = [0.229, 0.224, 0.225];

/// The most pixels an image file may declare (width x height) before it is decoded: a 250-megapixel
/// aerial frame decodes; a decompression bomb's header is refused. `hevpr serve` sets its own limit.
pub const MAX_PIXELS: u64 = 250_000_000;

/// Why image bytes are not a photo hevpr decodes.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum DecodeError {
    #[error("not a JPEG, PNG or TIFF image")]
    NotAnImage,
    #[error("{width} x {height} = {pixels} pixels is over the limit of {max} pixels")]
    TooManyPixels {
        width: u32,
        height: u32,
        pixels: u64,
        max: u64,
    },
    #[error("{width} x {height} has no pixels")]
    NoPixels { width: u32, height: u32 },
    #[error("cannot decode: {0}")]
    Unreadable(String),
}

/// Decodes JPEG, PNG or TIFF bytes, refusing by their header what would decode to more than
/// `max_pixels`, so a decompression bomb is never inflated: the one decoder of files and request
/// bodies.
pub fn decode_image(bytes: &[u8], max_pixels: u64) -> Result<image::DynamicImage, DecodeError> {
    use image::{ImageFormat, ImageReader};
    let reader = || {
        let r = ImageReader::new(std::io::Cursor::new(bytes))
            .with_guessed_format()
            .map_err(|e| DecodeError::Unreadable(e.to_string()))?;
        match r.format() {
            Some(ImageFormat::Jpeg | ImageFormat::Png | ImageFormat::Tiff) => Ok(r),
            _ => Err(DecodeError::NotAnImage),
        }
    };
    let (width, height) = reader()?
        .into_dimensions()
        .map_err(|e| DecodeError::Unreadable(format!("header: {e}")))?;
    let pixels = width as u64 * height as u64;
    if pixels > max_pixels {
        return Err(DecodeError::TooManyPixels {
            width,
            height,
            pixels,
            max: max_pixels,
        });
    }
    if pixels == 0 {
        return Err(DecodeError::NoPixels { width, height });
    }
    let mut r = reader()?;
    let mut limits = image::Limits::default();
    limits.max_image_width = Some(width);
    limits.max_image_height = Some(height);
    // Room for the decoded image at 16-bit RGBA, and the decoder's own buffers.
    limits.max_alloc = Some(pixels * 8 + (64 << 20));
    r.limits(limits);
    r.decode().map_err(|e| DecodeError::Unreadable(e.to_string()))
}

/// Bilinear sample of `img` at pixel-centre coordinates (col, row), clamped at the edges.
pub fn bilinear(img: &Rgb32FImage, col: f64, row: f64) -> [f32; 3] {
    let (w, h) = (img.width() as f64, img.height() as f64);
    let (c, r) = ((col - 0.5).clamp(0.0, w - 1.0), (row - 0.5).clamp(0.0, h - 1.0));
    let (c0, r0) = (c.floor(), r.floor());
    let (c1, r1) = ((c0 + 1.0).min(w - 1.0), (r0 + 1.0).min(h - 1.0));
    let (fc, fr) = ((c - c0) as f32, (r - r0) as f32);
    let p = |cc: f64, rr: f64| img.get_pixel(cc as u32, rr as u32).0;
    let (a, b, cq, d) = (p(c0, r0), p(c1, r0), p(c0, r1), p(c1, r1));
    std::array::from_fn(|k| {
        let top = a[k] + (b[k] - a[k]) * fc;
        let bottom = cq[k] + (d[k] - cq[k]) * fc;
        top + (bottom - top) * fr
    })
}

/// The photo turned north-up: the centred square of side = its shorter side, whose top edge faces north,
/// given the photo's heading (degrees clockwise from north to its top edge). The result is the square
/// the centre crop would take from a north-up photo, so it covers the ground a tile of the photo's level
/// covers. A photo whose shorter side exceeds `2 * size` pixels is first shrunk (antialiased) to that,
/// so the rotation's bilinear samples do not alias.
///
/// Corners: unless the heading is a multiple of 90 degrees, the turned square reaches outside the
/// photo near its corners (at 45 degrees 9% of a 4:3 photo's square, 17% of a square photo's). Those
/// pixels repeat the photo's nearest edge pixel. Measured on 100 simulated photos of any heading
/// (benches/README.md), place R@1 within 100 m: edge pixels 47%, the ImageNet mean (zero after
/// normalisation) 33%; a smaller square that stays inside the frame reached 58% but covers less ground
/// than the tile and drops height R@1 within 50 m from 59% to 52%, so it is not used.
pub fn north_up(img: &Rgb32FImage, heading: Degrees, size: u32) -> Rgb32FImage {
    let img = match shrunk_size(img.width(), img.height(), size) {
        Some((w, h)) => imageops::resize(img, w, h, imageops::FilterType::Triangle),
        None => img.clone(),
    };
    let (w, h) = (img.width() as f64, img.height() as f64);
    let side = img.width().min(img.height());
    let t = heading.0.to_radians();
    let (cos, sin) = (t.cos(), t.sin());
    Rgb32FImage::from_fn(side, side, |u, v| {
        let du = u as f64 + 0.5 - side as f64 / 2.0;
        let dv = v as f64 + 0.5 - side as f64 / 2.0;
        let col = w / 2.0 + du * cos + dv * sin;
        let row = h / 2.0 - du * sin + dv * cos;
        image::Rgb(bilinear(&img, col, row))
    })
}

/// A decoded photo as RGB in [0, 1], shrunk (antialiased) first when its shorter side exceeds
/// `2 * size`, so a large photo is never widened to f32 whole before it is turned.
pub fn shrunk(img: &DynamicImage, size: u32) -> Rgb32FImage {
    match shrunk_size(img.width(), img.height(), size) {
        Some((w, h)) => img.resize_exact(w, h, imageops::FilterType::Triangle).to_rgb32f(),
        None => img.to_rgb32f(),
    }
}

/// The size a `w` x `h` photo is shrunk to before it is turned: its shorter side `2 * size`, the aspect
/// kept; `None` when it is no larger than that.
fn shrunk_size(w: u32, h: u32, size: u32) -> Option<(u32, u32)> {
    let short = w.min(h);
    if short <= 2 * size {
        return None;
    }
    let s = (2 * size) as f64 / short as f64;
    let scaled = |v: u32| ((v as f64 * s).round() as u32).max(1);
    Some((scaled(w), scaled(h)))
}

/// Opens a JPEG, PNG or TIFF (8 or 16 bit, grey or colour) as RGB in [0, 1].
pub fn open(path: &Path) -> Result<Rgb32FImage, String> {
    let bytes = std::fs::read(path).map_err(|e| e.to_string())?;
    let img = decode_image(&bytes, MAX_PIXELS).map_err(|e| e.to_string())?;
    Ok(to_rgb32f(&img))
}

/// [`open`] of several images, decoded in parallel; each error names its file.
pub fn open_each<P: AsRef<Path> + Sync>(paths: &[P]) -> Vec<Result<Rgb32FImage, FileError>> {
    use rayon::prelude::*;
    paths
        .par_iter()
        .map(|p| open(p.as_ref()).map_err(|e| FileError::new(p.as_ref(), format!("not a readable image: {e}"))))
        .collect()
}

/// RGB in [0, 1] from any decoded image.
pub fn to_rgb32f(img: &DynamicImage) -> Rgb32FImage {
    img.to_rgb32f()
}

/// The centred square (side = the shorter side) of a `w` x `h` image: (x0, y0, side).
fn centre_square(w: u32, h: u32) -> (u32, u32, u32) {
    let side = w.min(h);
    // torchvision's CenterCrop rounds the offset to the nearest pixel.
    let offset = |len: u32| ((len - side) as f64 / 2.0).round() as u32;
    (offset(w), offset(h), side)
}

fn resize_to(crop: Rgb32FImage, size: u32) -> Rgb32FImage {
    if crop.width() == size {
        crop
    } else {
        imageops::resize(&crop, size, size, imageops::FilterType::Triangle)
    }
}

/// Centre-crops to a square (side = the shorter side) and resizes to `size` x `size` bilinearly.
pub fn square(img: &Rgb32FImage, size: u32) -> Rgb32FImage {
    let (x0, y0, side) = centre_square(img.width(), img.height());
    resize_to(imageops::crop_imm(img, x0, y0, side, side).to_image(), size)
}

/// [`square`] of a decoded image of any pixel type, cropping before the widening to f32 so a large photo
/// is never held as f32 whole; the result is the same.
pub fn square_from(img: &DynamicImage, size: u32) -> Rgb32FImage {
    let (x0, y0, side) = centre_square(img.width(), img.height());
    resize_to(img.crop_imm(x0, y0, side, side).to_rgb32f(), size)
}

/// Normalised CHW values of a square RGB image.
pub fn normalise(img: &Rgb32FImage) -> Vec<f32> {
    let (w, h) = img.dimensions();
    let n = (w * h) as usize;
    let mut out = vec![0f32; 3 * n];
    for (i, p) in img.pixels().enumerate() {
        for c in 0..3 {
            out[c * n + i] = (p.0[c] - MEAN[c]) / STD[c];
        }
    }
    out
}

/// A `[B, 3, size, size]` batch of preprocessed images.
pub fn batch(images: &[Rgb32FImage], size: usize, device: &Device) -> candle_core::Result<Tensor> {
    let mut data = Vec::with_capacity(images.len() * 3 * size * size);
    for img in images {
        data.extend(normalise(&square(img, size as u32)));
    }
    Tensor::from_vec(data, (images.len(), 3, size, size), device)
}
