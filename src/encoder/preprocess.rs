//! Image preprocessing for the encoder: centre square crop, bilinear resize (antialiased when shrinking,
//! like torchvision's Resize on PIL images), scaling to [0, 1] and ImageNet normalisation.

use crate::error::FileError;
use candle_core::{Device, Tensor};
use image::{imageops, DynamicImage, Rgb32FImage};
use std::path::Path;

/// ImageNet channel means.
pub const MEAN: [f32; 3] = [0.485, 0.456, 0.406];
/// ImageNet channel standard deviations.
pub const STD: [f32; 3] = [0.229, 0.224, 0.225];

/// Opens a JPEG, PNG or TIFF (8 or 16 bit, grey or colour) as RGB in [0, 1].
pub fn open(path: &Path) -> Result<Rgb32FImage, String> {
    let img = image::ImageReader::open(path)
        .map_err(|e| e.to_string())?
        .with_guessed_format()
        .map_err(|e| e.to_string())?
        .decode()
        .map_err(|e| e.to_string())?;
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

/// [`open_each`], stopping at the first file that fails.
pub fn open_all<P: AsRef<Path> + Sync>(paths: &[P]) -> Result<Vec<Rgb32FImage>, FileError> {
    open_each(paths).into_iter().collect()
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
