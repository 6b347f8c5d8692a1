//! Reading ground windows: each source warped by GDAL straight to the window's size in the planning CRS,
//! composited in recipe order by coverage, nodata and masks honoured; one reader per worker thread.

use super::{gdal_message, open_dataset, GroundWindow, ImageryError, Mosaic};
use crate::units::Metres;
use gdal::{Dataset, DriverManager};
use geo::BoundingRect;
use std::ffi::{c_char, c_int, CString};
use std::path::PathBuf;
use std::ptr::{null, null_mut};

impl Mosaic {
    /// Reads `windows` at `px` pixels in parallel, one reader per rayon worker, and passes each read to
    /// `f` with its index on that worker; results come back in input order.
    pub fn read_each<T, E>(
        &self,
        windows: &[GroundWindow],
        px: usize,
        f: impl Fn(usize, TilePixels) -> Result<T, E> + Sync + Send,
    ) -> Result<Vec<T>, E>
    where
        T: Send,
        E: From<ImageryError> + Send,
    {
        use rayon::prelude::*;
        windows
            .par_iter()
            .enumerate()
            .map_init(
                || self.reader(),
                |reader, (i, w)| {
                    let reader = reader.as_mut().map_err(|e| E::from(e.clone()))?;
                    f(i, reader.read(w, px)?)
                },
            )
            .collect()
    }

    /// A reader with its own GDAL handles: make one per worker thread.
    pub fn reader(&self) -> Result<TileReader<'_>, ImageryError> {
        let mut handles = Vec::new();
        for s in &self.sources {
            let ds = open_dataset(&s.path)?;
            let mut args = vec!["-of".to_string(), "VRT".to_string()];
            for b in &s.bands {
                args.push("-b".into());
                args.push(b.to_string());
            }
            let vrt = translate(&ds, &args).map_err(|message| ImageryError::Read {
                path: s.path.clone(),
                message,
            })?;
            handles.push(SourceHandle { vrt, _ds: ds });
        }
        let mem = DriverManager::get_driver_by_name("MEM").map_err(|e| ImageryError::Read {
            path: PathBuf::from("MEM"),
            message: gdal_message(e),
        })?;
        Ok(TileReader {
            mosaic: self,
            handles,
            mem,
        })
    }
}

struct SourceHandle {
    // Declared first so it is dropped before the dataset it reads from.
    vrt: Dataset,
    _ds: Dataset,
}

/// Pixels of one ground window, composited over the mosaic.
#[derive(Debug, Clone)]
pub struct TilePixels {
    /// Side in pixels.
    pub px: usize,
    /// Interleaved RGB, row-major from the north-west corner.
    pub rgb: Vec<u8>,
    /// Per pixel, how much of it valid source pixels cover, 0 (none) to 255 (all).
    pub cover: Vec<u8>,
    /// Fraction of the window covered by valid source pixels, 0..=1.
    pub valid_fraction: f64,
    /// Indices (mosaic order) of the sources that gave valid pixels.
    pub sources: Vec<usize>,
}

impl TilePixels {
    /// The pixels as RGB in [0, 1], the encoder's input.
    pub fn to_rgb32f(&self) -> image::Rgb32FImage {
        let rgb =
            image::RgbImage::from_raw(self.px as u32, self.px as u32, self.rgb.clone()).expect("px * px * 3 bytes");
        image::DynamicImage::ImageRgb8(rgb).to_rgb32f()
    }
}

/// Reads ground windows; holds one GDAL handle per source, so use one reader per thread.
pub struct TileReader<'m> {
    mosaic: &'m Mosaic,
    handles: Vec<SourceHandle>,
    mem: gdal::Driver,
}

/// The resampling for a read: area-weighted average when shrinking, bilinear when enlarging.
pub fn resampling_for(source_pixel: Metres, target_pixel: Metres) -> &'static str {
    if target_pixel.0 > source_pixel.0 {
        "average"
    } else {
        "bilinear"
    }
}

impl TileReader<'_> {
    /// Reads `window` (in the planning CRS, or another) at `px` x `px` pixels: each source is warped
    /// straight to the final size (average when
    /// shrinking, bilinear when enlarging), scaled to 8 bits and composited in mosaic order by its alpha.
    pub fn read(&mut self, window: &GroundWindow, px: usize) -> Result<TilePixels, ImageryError> {
        let n = px * px;
        let mut acc = vec![0f32; n * 3];
        let mut cover = vec![0f32; n];
        let mut used = Vec::new();
        let rect = window.rect();
        // A window in another CRS than the mosaic's (a web map tile) is warped to that CRS.
        let other_crs = window.epsg != self.mosaic.epsg;
        let wkt = if other_crs {
            super::srs_from_epsg(window.epsg)
                .and_then(|s| s.to_wkt())
                .map_err(|e| ImageryError::Read {
                    path: PathBuf::from(window.epsg.to_string()),
                    message: gdal_message(e),
                })?
        } else {
            self.mosaic.srs_wkt.clone()
        };
        for (i, (source, handle)) in self.mosaic.sources.iter().zip(&self.handles).enumerate() {
            let Some(fb) = source.footprint.bounding_rect() else {
                continue;
            };
            if !other_crs
                && (fb.max().x <= rect.min().x
                    || fb.min().x >= rect.max().x
                    || fb.max().y <= rect.min().y
                    || fb.min().y >= rect.max().y)
            {
                continue;
            }
            let read_err = |message: String| ImageryError::Read {
                path: source.path.clone(),
                message,
            };
            let nb = source.bands.len();
            let dst = window_dataset::<f32>(&self.mem, window, px, nb + 1, &wkt).map_err(read_err)?;
            let alg = resampling_for(source.pixel_size_m, Metres(window.side.0 / px as f64));
            warp(
                &handle.vrt,
                &dst,
                &["-r", alg, "-dstalpha", "-wt", "Float32", "-et", "0"],
            )
            .map_err(read_err)?;
            let band = |b: usize| read_square::<f32>(&dst, b, px).map_err(read_err);
            let alpha = band(nb + 1)?;
            if alpha.iter().all(|&a| a <= 0.0) {
                continue;
            }
            used.push(i);
            let colour: Vec<Vec<f32>> = (1..=nb).map(band).collect::<Result<_, _>>()?;
            for p in 0..n {
                let a = (alpha[p] / 255.0).clamp(0.0, 1.0);
                if a <= 0.0 {
                    continue;
                }
                for c in 0..3 {
                    let b = if nb == 1 { 0 } else { c };
                    let v = source.stretch.apply(b, colour[b][p]);
                    acc[p * 3 + c] = acc[p * 3 + c] * (1.0 - a) + v * a;
                }
                cover[p] = cover[p] * (1.0 - a) + a;
            }
        }
        let valid_fraction = cover.iter().map(|&c| c as f64).sum::<f64>() / n as f64;
        let rgb = acc.iter().map(|&v| v.round().clamp(0.0, 255.0) as u8).collect();
        let cover = cover
            .iter()
            .map(|&c| (c * 255.0).round().clamp(0.0, 255.0) as u8)
            .collect();
        Ok(TilePixels {
            px,
            rgb,
            cover,
            valid_fraction,
            sources: used,
        })
    }
}

/// An in-memory dataset of `bands` bands holding `window` at `px` x `px` pixels in the CRS `wkt`: what
/// [`warp`] fills.
pub(super) fn window_dataset<T: gdal::raster::GdalType>(
    mem: &gdal::Driver,
    window: &GroundWindow,
    px: usize,
    bands: usize,
    wkt: &str,
) -> Result<Dataset, String> {
    let mut ds = mem
        .create_with_band_type::<T, _>("", px, px, bands)
        .map_err(gdal_message)?;
    ds.set_geo_transform(&window.geo_transform(px)).map_err(gdal_message)?;
    ds.set_projection(wkt).map_err(gdal_message)?;
    Ok(ds)
}

/// Band `b` (1-based) of a `px` x `px` dataset, row-major.
pub(super) fn read_square<T: gdal::raster::GdalType + Copy>(
    ds: &Dataset,
    b: usize,
    px: usize,
) -> Result<Vec<T>, String> {
    let band = ds.rasterband(b).map_err(gdal_message)?;
    let buf = band
        .read_as::<T>((0, 0), (px, px), (px, px), None)
        .map_err(gdal_message)?;
    Ok(buf.into_shape_and_vec().1)
}

fn c_args(args: &[&str]) -> Result<Vec<CString>, String> {
    args.iter()
        .map(|a| CString::new(*a).map_err(|e| e.to_string()))
        .collect()
}

fn last_gdal_error(what: &str) -> String {
    // SAFETY: CPLGetLastErrorMsg returns a pointer to a thread-local, NUL-terminated buffer.
    let msg = unsafe { std::ffi::CStr::from_ptr(gdal_sys::CPLGetLastErrorMsg()) }
        .to_string_lossy()
        .into_owned();
    if msg.trim().is_empty() {
        format!("{what} failed")
    } else {
        format!("{what}: {msg}")
    }
}

/// gdal_translate into an in-memory dataset; used for band-selecting VRTs that keep nodata and masks.
/// The gdal crate wraps neither gdal_translate nor gdalwarp with a destination dataset, hence the FFI.
fn translate(src: &Dataset, args: &[String]) -> Result<Dataset, String> {
    let refs: Vec<&str> = args.iter().map(String::as_str).collect();
    let owned = c_args(&refs)?;
    let mut argv: Vec<*mut c_char> = owned
        .iter()
        .map(|s| s.as_ptr() as *mut c_char)
        .chain([null_mut()])
        .collect();
    let dest = CString::new("").expect("no NUL");
    // SAFETY: argv is NUL-terminated and outlives the call; options are freed after use; the returned
    // handle is owned by the new Dataset.
    unsafe {
        let opts = gdal_sys::GDALTranslateOptionsNew(argv.as_mut_ptr(), null_mut());
        if opts.is_null() {
            return Err(last_gdal_error("gdal_translate options"));
        }
        let mut usage: c_int = 0;
        let h = gdal_sys::GDALTranslate(dest.as_ptr(), src.c_dataset(), opts, &mut usage);
        gdal_sys::GDALTranslateOptionsFree(opts);
        if h.is_null() {
            return Err(last_gdal_error("gdal_translate"));
        }
        Ok(Dataset::from_c_dataset(h))
    }
}

/// gdalwarp from `src` into the existing `dst`.
pub(super) fn warp(src: &Dataset, dst: &Dataset, args: &[&str]) -> Result<(), String> {
    let owned = c_args(args)?;
    let mut argv: Vec<*mut c_char> = owned
        .iter()
        .map(|s| s.as_ptr() as *mut c_char)
        .chain([null_mut()])
        .collect();
    // SAFETY: as in `translate`; GDALWarp writes into dst and returns its handle, which stays owned by dst.
    unsafe {
        let opts = gdal_sys::GDALWarpAppOptionsNew(argv.as_mut_ptr(), null_mut());
        if opts.is_null() {
            return Err(last_gdal_error("gdalwarp options"));
        }
        let mut srcs = [src.c_dataset()];
        let mut usage: c_int = 0;
        let h = gdal_sys::GDALWarp(null(), dst.c_dataset(), 1, srcs.as_mut_ptr(), opts, &mut usage);
        gdal_sys::GDALWarpAppOptionsFree(opts);
        if h.is_null() {
            return Err(last_gdal_error("gdalwarp"));
        }
    }
    Ok(())
}
