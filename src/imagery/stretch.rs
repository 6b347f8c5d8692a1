//! How a source's values become 8-bit: none for 8-bit data, else a range or a percentile stretch computed
//! once from a bounded decimated read.

use super::{gdal_message, open_dataset, ImageryError, Source, Stretch, STATS_MAX_PX};
use crate::recipe::{ScalingMethod, ScalingSpec};
use gdal::raster::GdalDataType;

pub(super) fn initial_stretch(spec: Option<&ScalingSpec>, data_type: GdalDataType, bands: usize) -> Stretch {
    match spec {
        None if data_type == GdalDataType::UInt8 => Stretch::None,
        None => Stretch::Pending {
            low_pct: 2.0,
            high_pct: 98.0,
        },
        Some(s) => match s.method {
            ScalingMethod::None => Stretch::None,
            ScalingMethod::Percentile => Stretch::Pending {
                low_pct: s.low_pct.unwrap_or(2.0),
                high_pct: s.high_pct.unwrap_or(98.0),
            },
            ScalingMethod::Range => Stretch::Linear {
                low: vec![s.min.expect("validated"); bands],
                high: vec![s.max.expect("validated"); bands],
                from: "range".into(),
            },
        },
    }
}

/// Values and validity (mask > 0) of a bounded sample of a band: a decimated read of the band, or of
/// an overview, when that reads at most a few times [`STATS_MAX_PX`] squared pixels; else a grid of
/// small full-resolution windows spread over the raster, so a huge raster is never read whole.
fn sample_band(band: &gdal::raster::RasterBand, size: (usize, usize)) -> gdal::errors::Result<(Vec<f64>, Vec<u8>)> {
    const WHOLE_MAX_PX: usize = STATS_MAX_PX * 8;
    const GRID: usize = 32;
    const WINDOW_PX: usize = 32;
    let decimated =
        |b: &gdal::raster::RasterBand, (w, h): (usize, usize)| -> gdal::errors::Result<(Vec<f64>, Vec<u8>)> {
            let scale = (w.max(h) as f64 / STATS_MAX_PX as f64).max(1.0);
            let shape = (
                ((w as f64 / scale).round() as usize).max(1),
                ((h as f64 / scale).round() as usize).max(1),
            );
            let values = b.read_as::<f64>((0, 0), (w, h), shape, None)?.data().to_vec();
            let valid = b
                .open_mask_band()?
                .read_as::<u8>((0, 0), (w, h), shape, None)?
                .data()
                .to_vec();
            Ok((values, valid))
        };
    if size.0.max(size.1) <= WHOLE_MAX_PX {
        return decimated(band, size);
    }
    for i in 0..band.overview_count()?.max(0) as usize {
        let ov = band.overview(i)?;
        let ov_size = ov.size();
        if ov_size.0.max(ov_size.1) <= WHOLE_MAX_PX && ov_size.0.max(ov_size.1) >= STATS_MAX_PX {
            return decimated(&ov, ov_size);
        }
    }
    let mask = band.open_mask_band()?;
    let (mut values, mut valid) = (Vec::new(), Vec::new());
    let (ww, wh) = (WINDOW_PX.min(size.0), WINDOW_PX.min(size.1));
    for gy in 0..GRID {
        for gx in 0..GRID {
            let x = ((size.0 - ww) * (2 * gx + 1) / (2 * GRID)) as isize;
            let y = ((size.1 - wh) * (2 * gy + 1) / (2 * GRID)) as isize;
            values.extend_from_slice(band.read_as::<f64>((x, y), (ww, wh), (ww, wh), None)?.data());
            valid.extend_from_slice(mask.read_as::<u8>((x, y), (ww, wh), (ww, wh), None)?.data());
        }
    }
    Ok((values, valid))
}

pub(super) fn percentile_stretch(s: &Source, low_pct: f64, high_pct: f64) -> Result<Stretch, ImageryError> {
    let ds = open_dataset(&s.path)?;
    let read_err = |e: gdal::errors::GdalError| ImageryError::Read {
        path: s.path.clone(),
        message: gdal_message(e),
    };
    let (mut low, mut high) = (Vec::new(), Vec::new());
    for &b in &s.bands {
        let band = ds.rasterband(b).map_err(read_err)?;
        let (values, valid) = sample_band(&band, (s.width_px, s.height_px)).map_err(read_err)?;
        let nodata = band.no_data_value();
        let mut v: Vec<f64> = values
            .iter()
            .zip(&valid)
            .filter(|(x, m)| **m > 0 && x.is_finite() && nodata.is_none_or(|nd| **x != nd))
            .map(|(x, _)| *x)
            .collect();
        if v.is_empty() {
            return Err(ImageryError::NoValidPixels {
                path: s.path.clone(),
                band: b,
            });
        }
        v.sort_by(f64::total_cmp);
        let at = |p: f64| v[((p / 100.0) * (v.len() - 1) as f64).round() as usize];
        let (lo, mut hi) = (at(low_pct), at(high_pct));
        if hi <= lo {
            hi = lo + 1.0;
        }
        low.push(lo);
        high.push(hi);
    }
    Ok(Stretch::Linear {
        low,
        high,
        from: format!("percentile {low_pct}-{high_pct}"),
    })
}
