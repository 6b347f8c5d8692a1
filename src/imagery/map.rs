//! The database's map: the mosaic composited to 8-bit RGB in the planning CRS, at the sources' own
//! resolution (or a coarser cap), written as a Cloud-Optimized GeoTIFF by GDAL's COG driver (JPEG, internal
//! overviews, a mask where no source covers), so that a lookup can read the ground around a candidate
//! tile again at the photo's resolution.

use super::{gdal_message, read, GroundWindow, ImageryError, Mosaic};
use crate::units::{Epsg, Metres};
use gdal::raster::{Buffer, RasterCreationOptions};
use gdal::{Dataset, DriverManager};
use geo::{Coord, Rect};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// JPEG quality of the map's pixels (GDAL's scale, 1-100).
pub const MAP_JPEG_QUALITY: u8 = 85;
/// Side of the square windows the map is read in, and of the COG's internal tiles.
const BLOCK_PX: usize = 512;
/// Bits per pixel the map takes, overviews included: JPEG at quality 85 measured 3.2 on the sample's
/// imagery, and the overviews add a third.
const BITS_PER_PIXEL: f64 = 3.2 * 4.0 / 3.0;
/// The most pixels a map may have (about 2.5 GB as a COG); a recipe over it sets a coarser `refine.gsd_m`.
pub const MAX_MAP_PIXELS: u64 = 5_000_000_000;

/// Where and how finely the map covers the ground.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct MapGrid {
    /// The planning CRS.
    pub epsg: Epsg,
    /// West edge, metres.
    pub min_x_m: f64,
    /// North edge, metres.
    pub max_y_m: f64,
    /// Ground size of one map pixel, metres.
    pub gsd_m: f64,
    pub width_px: usize,
    pub height_px: usize,
}

impl MapGrid {
    /// The grid over `rect` (planning CRS) at `gsd`, whole pixels from its north-west corner.
    pub fn over(rect: Rect, gsd: Metres, epsg: Epsg) -> MapGrid {
        MapGrid {
            epsg,
            min_x_m: rect.min().x,
            max_y_m: rect.max().y,
            gsd_m: gsd.0,
            width_px: (rect.width() / gsd.0).ceil().max(1.0) as usize,
            height_px: (rect.height() / gsd.0).ceil().max(1.0) as usize,
        }
    }

    /// Pixels of the full-resolution image.
    pub fn pixels(&self) -> u64 {
        self.width_px as u64 * self.height_px as u64
    }

    /// What the COG is expected to take on disk, overviews included.
    pub fn estimated_bytes(&self) -> u64 {
        (self.pixels() as f64 * BITS_PER_PIXEL / 8.0) as u64
    }

    /// The ground the grid covers, planning CRS.
    pub fn rect(&self) -> Rect {
        Rect::new(
            Coord {
                x: self.min_x_m,
                y: self.max_y_m - self.height_px as f64 * self.gsd_m,
            },
            Coord {
                x: self.min_x_m + self.width_px as f64 * self.gsd_m,
                y: self.max_y_m,
            },
        )
    }

    fn geo_transform(&self) -> [f64; 6] {
        [self.min_x_m, self.gsd_m, 0.0, self.max_y_m, 0.0, -self.gsd_m]
    }
}

/// Composites the mosaic over `grid` and writes it to `out` as a COG. The pixels go first to an
/// uncompressed tiled GeoTIFF beside `out` (removed after), which the COG driver then copies with its
/// overviews; `out` should be a staging name ([`crate::staging::partial_path`]) that the caller renames.
pub fn write_map(mosaic: &Mosaic, grid: &MapGrid, out: &Path) -> Result<(), ImageryError> {
    let write_err = |path: &Path, message: String| ImageryError::Write {
        path: path.to_path_buf(),
        message,
    };
    // Hidden and ending as `out`'s staging name does, so that a run killed here leaves a temporary that
    // the next run removes.
    let name = out
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let raw_path = out.with_file_name(format!(".raw{name}"));
    let result = (|| {
        let raw = create_raw(mosaic, grid, &raw_path)?;
        fill(mosaic, grid, &raw, &raw_path)?;
        let cog = DriverManager::get_driver_by_name("COG").map_err(|e| write_err(out, gdal_message(e)))?;
        let quality = format!("QUALITY={MAP_JPEG_QUALITY}");
        let block = format!("BLOCKSIZE={BLOCK_PX}");
        let options = RasterCreationOptions::from_iter(["COMPRESS=JPEG", quality.as_str(), block.as_str()]);
        raw.create_copy(&cog, out, &options)
            .map_err(|e| write_err(out, gdal_message(e)))?;
        Ok(())
    })();
    let _ = std::fs::remove_file(&raw_path);
    result
}

/// The GeoTIFF the blocks are written into: RGB and an alpha band, which the COG driver turns into the
/// JPEG's mask.
fn create_raw(mosaic: &Mosaic, grid: &MapGrid, path: &Path) -> Result<Dataset, ImageryError> {
    let err = |message: String| ImageryError::Write {
        path: path.to_path_buf(),
        message,
    };
    let gtiff = DriverManager::get_driver_by_name("GTiff").map_err(|e| err(gdal_message(e)))?;
    let block = format!("BLOCKXSIZE={BLOCK_PX}");
    let block_y = format!("BLOCKYSIZE={BLOCK_PX}");
    let options = RasterCreationOptions::from_iter(["TILED=YES", "BIGTIFF=IF_SAFER", block.as_str(), block_y.as_str()]);
    let mut ds = gtiff
        .create_with_band_type_with_options::<u8, _>(path, grid.width_px, grid.height_px, 4, &options)
        .map_err(|e| err(gdal_message(e)))?;
    ds.set_geo_transform(&grid.geo_transform())
        .map_err(|e| err(gdal_message(e)))?;
    ds.set_projection(&mosaic.srs_wkt).map_err(|e| err(gdal_message(e)))?;
    use gdal::raster::ColorInterpretation as C;
    for (b, ci) in [C::RedBand, C::GreenBand, C::BlueBand, C::AlphaBand]
        .into_iter()
        .enumerate()
    {
        ds.rasterband(b + 1)
            .and_then(|mut band| band.set_color_interpretation(ci))
            .map_err(|e| err(gdal_message(e)))?;
    }
    Ok(ds)
}

/// Reads the grid in square blocks, a row of blocks at a time in parallel, and writes each block's
/// colour and coverage.
fn fill(mosaic: &Mosaic, grid: &MapGrid, raw: &Dataset, path: &Path) -> Result<(), ImageryError> {
    let err = |message: String| ImageryError::Write {
        path: path.to_path_buf(),
        message,
    };
    let side = Metres(BLOCK_PX as f64 * grid.gsd_m);
    let cols = grid.width_px.div_ceil(BLOCK_PX);
    let rows = grid.height_px.div_ceil(BLOCK_PX);
    let mut bands = (1..=4)
        .map(|b| raw.rasterband(b))
        .collect::<Result<Vec<_>, _>>()
        .map_err(|e| err(gdal_message(e)))?;
    for row in 0..rows {
        let windows: Vec<GroundWindow> = (0..cols)
            .map(|col| GroundWindow {
                min_x: Metres(grid.min_x_m + col as f64 * side.0),
                max_y: Metres(grid.max_y_m - row as f64 * side.0),
                side,
                epsg: grid.epsg,
            })
            .collect();
        let blocks = mosaic.read_each(&windows, BLOCK_PX, |_, pixels| Ok::<_, ImageryError>(pixels))?;
        for (col, pixels) in blocks.into_iter().enumerate() {
            let (x0, y0) = (col * BLOCK_PX, row * BLOCK_PX);
            let w = BLOCK_PX.min(grid.width_px - x0);
            let h = BLOCK_PX.min(grid.height_px - y0);
            for (b, band) in bands.iter_mut().enumerate() {
                let mut data = Vec::with_capacity(w * h);
                for y in 0..h {
                    let line = y * BLOCK_PX;
                    data.extend((line..line + w).map(|p| match b {
                        3 => pixels.cover[p],
                        c => pixels.rgb[p * 3 + c],
                    }));
                }
                let mut buffer = Buffer::new((w, h), data);
                band.write((x0 as isize, y0 as isize), (w, h), &mut buffer)
                    .map_err(|e| err(gdal_message(e)))?;
            }
        }
    }
    Ok(())
}

/// A database's map, opened for reading windows around candidate tiles.
pub struct MapRaster {
    path: PathBuf,
    ds: Dataset,
    grid: MapGrid,
}

impl MapRaster {
    /// Opens the COG at `path`, which should hold `grid`.
    pub fn open(path: &Path) -> Result<MapRaster, ImageryError> {
        let ds = super::open_dataset(path)?;
        let gt = ds.geo_transform().map_err(|_| ImageryError::NoGeoTransform {
            path: path.to_path_buf(),
        })?;
        let (width_px, height_px) = ds.raster_size();
        if ds.raster_count() < 3 || gt[2] != 0.0 || gt[4] != 0.0 || gt[1] <= 0.0 || (gt[1] + gt[5]).abs() > 1e-9 * gt[1]
        {
            return Err(ImageryError::Georeference {
                path: path.to_path_buf(),
                problem: "a map must be north-up RGB with square pixels".into(),
            });
        }
        let epsg = ds
            .spatial_ref()
            .ok()
            .and_then(|s| s.auth_code().ok())
            .map(|c| Epsg(c as u32))
            .ok_or_else(|| ImageryError::NoCrs {
                path: path.to_path_buf(),
            })?;
        let grid = MapGrid {
            epsg,
            min_x_m: gt[0],
            max_y_m: gt[3],
            gsd_m: gt[1],
            width_px,
            height_px,
        };
        Ok(MapRaster {
            path: path.to_path_buf(),
            ds,
            grid,
        })
    }

    /// The grid the map holds.
    pub fn grid(&self) -> &MapGrid {
        &self.grid
    }

    /// Reads `window` at `px` x `px` pixels, warped by GDAL from the overview nearest that resolution
    /// (bilinear): interleaved RGB and the fraction of the window the map covers (black outside it).
    pub fn read(&self, window: &GroundWindow, px: usize) -> Result<(Vec<u8>, f64), ImageryError> {
        let rgba = self.read_rgba(window, px)?;
        let covered = rgba.chunks_exact(4).map(|p| p[3] as f64 / 255.0).sum::<f64>();
        let rgb = rgba
            .chunks_exact(4)
            .flat_map(|p| if p[3] > 0 { [p[0], p[1], p[2]] } else { [0; 3] })
            .collect();
        Ok((rgb, covered / (px * px) as f64))
    }

    /// Reads `window` (in its own CRS, which may differ from the map's) at `px` x `px` pixels, warped by
    /// GDAL from the overview nearest that resolution (bilinear): interleaved RGBA, alpha 0 where the map
    /// does not reach.
    pub fn read_rgba(&self, window: &GroundWindow, px: usize) -> Result<Vec<u8>, ImageryError> {
        let err = |message: String| ImageryError::Read {
            path: self.path.clone(),
            message,
        };
        let mem = DriverManager::get_driver_by_name("MEM").map_err(|e| err(gdal_message(e)))?;
        let wkt = if window.epsg == self.grid.epsg {
            self.ds.projection()
        } else {
            super::srs_from_epsg(window.epsg)
                .and_then(|s| s.to_wkt())
                .map_err(|e| err(gdal_message(e)))?
        };
        let dst = read::window_dataset::<u8>(&mem, window, px, 4, &wkt).map_err(err)?;
        // Within the map's CRS the transform is exact; into another (a web map's) GDAL's approximation
        // within an eighth of a pixel, its default, is several times faster.
        let error_px = if window.epsg == self.grid.epsg { "0" } else { "0.125" };
        read::warp(&self.ds, &dst, &["-r", "bilinear", "-dstalpha", "-et", error_px]).map_err(err)?;
        let band = |b: usize| read::read_square::<u8>(&dst, b, px).map_err(err);
        let bands = [band(1)?, band(2)?, band(3)?, band(4)?];
        Ok((0..px * px).flat_map(|p| bands.each_ref().map(|b| b[p])).collect())
    }
}
