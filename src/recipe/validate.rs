//! Recipe validation, section by section: every impossible value is an error naming the file and the key.

use super::{is_iso_date, Recipe, RecipeError, ScalingMethod, ScalingSpec, MAX_LEVELS};
use crate::levels::{MAX_FOOTPRINT_M, MAX_HEIGHT_M};

/// `Ok` when `v` is a positive finite number, else the error of `key`.
fn positive(r: &Recipe, key: &str, v: f64) -> Result<(), RecipeError> {
    if v.is_finite() && v > 0.0 {
        Ok(())
    } else {
        Err(r.invalid(key, format!("must be a positive number, not {v}")))
    }
}

impl Recipe {
    /// Every section's checks, in file order.
    pub(super) fn validate(&self) -> Result<(), RecipeError> {
        self.validate_area()?;
        self.validate_imagery()?;
        self.validate_camera()?;
        self.validate_levels()?;
        self.validate_tiles()?;
        self.validate_database_and_encoder()
    }

    /// `[area]`: a name, a bounding box with min below max, not both a box and a polygon.
    fn validate_area(&self) -> Result<(), RecipeError> {
        if self.area.name.trim().is_empty() {
            return Err(self.invalid("area.name", "must not be empty"));
        }
        if let Some([x0, y0, x1, y1]) = self.area.bbox {
            if !(x0 < x1 && y0 < y1 && [x0, y0, x1, y1].iter().all(|v| v.is_finite())) {
                return Err(self.invalid(
                    "area.bbox",
                    format!("must be [min_x, min_y, max_x, max_y] with min < max, not [{x0}, {y0}, {x1}, {y1}]"),
                ));
            }
        }
        if self.area.bbox.is_some() && self.area.polygon.is_some() {
            return Err(self.invalid("area.polygon", "give either area.bbox or area.polygon, not both"));
        }
        Ok(())
    }

    /// `[[imagery]]`: at least one, 1 or 3 bands numbered from 1, ISO dates, valid scaling, unique names.
    fn validate_imagery(&self) -> Result<(), RecipeError> {
        if self.imagery.is_empty() {
            return Err(self.invalid("imagery", "at least one [[imagery]] entry is needed"));
        }
        for (i, img) in self.imagery.iter().enumerate() {
            let key = |k: &str| format!("imagery[{i}].{k}");
            if let Some(bands) = &img.bands {
                if bands.len() != 1 && bands.len() != 3 {
                    return Err(self.invalid(
                        key("bands"),
                        format!("must list 3 bands (R, G, B) or 1 (grey), not {}", bands.len()),
                    ));
                }
                if let Some(b) = bands.iter().find(|&&b| b == 0) {
                    return Err(self.invalid(key("bands"), format!("band numbers start at 1, not {b}")));
                }
            }
            if let Some(date) = &img.date {
                if !is_iso_date(date) {
                    return Err(self.invalid(key("date"), format!("must be YYYY-MM-DD, not {date:?}")));
                }
            }
            if let Some(s) = &img.scaling {
                self.validate_scaling(&key("scaling"), s)?;
            }
        }
        let names: Vec<String> = self.imagery.iter().map(|i| i.display_name()).collect();
        for (i, n) in names.iter().enumerate() {
            if names[..i].contains(n) {
                return Err(self.invalid(
                    format!("imagery[{i}].name"),
                    format!("{n:?} is already the name of an earlier entry; names must be unique"),
                ));
            }
        }
        Ok(())
    }

    /// `[camera]`: positive sizes and exactly one of a focal length and a field of view.
    fn validate_camera(&self) -> Result<(), RecipeError> {
        let cam = &self.camera;
        positive(self, "camera.width_px", cam.width_px)?;
        positive(self, "camera.height_px", cam.height_px)?;
        match (cam.focal_px, cam.hfov_deg) {
            (Some(f), None) => positive(self, "camera.focal_px", f)?,
            (None, Some(h)) => {
                if !(h > 0.0 && h < 180.0) {
                    return Err(self.invalid("camera.hfov_deg", format!("must lie in (0, 180) degrees, not {h}")));
                }
            }
            (Some(_), Some(_)) => {
                return Err(self.invalid(
                    "camera.hfov_deg",
                    "give either camera.focal_px or camera.hfov_deg, not both",
                ))
            }
            (None, None) => {
                return Err(self.invalid("camera.focal_px", "missing: give camera.focal_px or camera.hfov_deg"))
            }
        }
        Ok(())
    }

    /// `[levels]`: a positive range and interval, no more levels than a database holds, none too high or too wide.
    fn validate_levels(&self) -> Result<(), RecipeError> {
        let cam = &self.camera;
        let lv = &self.levels;
        positive(self, "levels.min_height_m", lv.min_height_m)?;
        positive(self, "levels.interval_m", lv.interval_m)?;
        if lv.max_height_m <= lv.min_height_m || lv.max_height_m.is_nan() {
            return Err(self.invalid(
                "levels.max_height_m",
                format!(
                    "{} must be above levels.min_height_m ({})",
                    lv.max_height_m, lv.min_height_m
                ),
            ));
        }
        let count = ((lv.max_height_m - lv.min_height_m) / lv.interval_m).ceil();
        if count > MAX_LEVELS as f64 {
            return Err(self.invalid(
                "levels.interval_m",
                format!(
                    "{} m over {}..{} m makes {count} levels, more than the {MAX_LEVELS} a database holds",
                    lv.interval_m, lv.min_height_m, lv.max_height_m
                ),
            ));
        }
        if let Some(top) = self.levels().last() {
            if top.max_m > MAX_HEIGHT_M {
                return Err(self.invalid(
                    "levels.max_height_m",
                    format!(
                        "the levels reach {} m in whole intervals of {} m, above the {} m hevpr plans for",
                        top.max_m.0, lv.interval_m, MAX_HEIGHT_M.0
                    ),
                ));
            }
            if top.footprint_m.0.is_nan() || top.footprint_m > MAX_FOOTPRINT_M {
                let key = match cam.focal_px {
                    Some(_) => "camera.focal_px",
                    None => "camera.hfov_deg",
                };
                return Err(self.invalid(
                    key,
                    format!(
                        "tiles at {} m would be {:.0} m across, wider than the {} m hevpr cuts",
                        top.centre_m.0, top.footprint_m.0, MAX_FOOTPRINT_M.0
                    ),
                ));
            }
        }
        Ok(())
    }

    /// `[tiles]`: one stride form, fractions in range, an input size the encoder takes.
    fn validate_tiles(&self) -> Result<(), RecipeError> {
        let t = &self.tiles;
        match (t.stride_m, t.stride_fraction) {
            (Some(_), Some(_)) => {
                return Err(self.invalid(
                    "tiles.stride_fraction",
                    "give either tiles.stride_m or tiles.stride_fraction, not both",
                ))
            }
            (Some(s), None) => positive(self, "tiles.stride_m", s)?,
            (None, Some(f)) => {
                if !(f > 0.0 && f <= 1.0) {
                    return Err(self.invalid("tiles.stride_fraction", format!("must lie in (0, 1], not {f}")));
                }
            }
            (None, None) => {}
        }
        if !(0.0..=1.0).contains(&t.min_valid_fraction) {
            return Err(self.invalid(
                "tiles.min_valid_fraction",
                format!("must lie in [0, 1], not {}", t.min_valid_fraction),
            ));
        }
        if !(16..=4096).contains(&t.input_px) {
            return Err(self.invalid("tiles.input_px", format!("must lie in 16..=4096, not {}", t.input_px)));
        }
        Ok(())
    }

    /// `[height_database]`, `[encoder]` and `[refine]`: at least one sample, a batch size, a weights file, a
    /// positive map pixel.
    fn validate_database_and_encoder(&self) -> Result<(), RecipeError> {
        if self.height_database.samples_per_level == 0 {
            return Err(self.invalid("height_database.samples_per_level", "must be at least 1"));
        }
        if self.encoder.batch_size == 0 {
            return Err(self.invalid("encoder.batch_size", "must be at least 1"));
        }
        if self.encoder.weights.trim().is_empty() {
            return Err(self.invalid("encoder.weights", "must name a weights file or `default`"));
        }
        if let Some(g) = self.refine.gsd_m {
            if !(g.is_finite() && g > 0.0) {
                return Err(self.invalid("refine.gsd_m", format!("must be a positive number of metres, not {g}")));
            }
        }
        if self.self_check.photos > super::MAX_CHECK_PHOTOS {
            return Err(self.invalid(
                "self_check.photos",
                format!("{} is more than {}", self.self_check.photos, super::MAX_CHECK_PHOTOS),
            ));
        }
        if self.index.bytes_per_tile == 0 {
            return Err(self.invalid("index.bytes_per_tile", "must be at least 1 (one byte per subspace)"));
        }
        if self.index.lists == Some(0) {
            return Err(self.invalid("index.lists", "must be at least 1"));
        }
        if self.index.lists.is_some() && self.index.kind != crate::choice::IndexKind::IvfPq {
            return Err(self.invalid(
                "index.lists",
                format!(
                    "applies to kind = \"ivf-pq\" only, not {:?}",
                    self.index.kind.to_string()
                ),
            ));
        }
        Ok(())
    }

    fn validate_scaling(&self, key: &str, s: &ScalingSpec) -> Result<(), RecipeError> {
        let stray = |name: &str, present: bool| {
            if present {
                Err(self.invalid(
                    format!("{key}.{name}"),
                    format!("does not apply to method {:?}", s.method),
                ))
            } else {
                Ok(())
            }
        };
        match s.method {
            ScalingMethod::None => {
                stray("low_pct", s.low_pct.is_some())?;
                stray("high_pct", s.high_pct.is_some())?;
                stray("min", s.min.is_some())?;
                stray("max", s.max.is_some())?;
            }
            ScalingMethod::Percentile => {
                stray("min", s.min.is_some())?;
                stray("max", s.max.is_some())?;
                let (lo, hi) = (s.low_pct.unwrap_or(2.0), s.high_pct.unwrap_or(98.0));
                if !(0.0 <= lo && lo < hi && hi <= 100.0) {
                    return Err(self.invalid(
                        format!("{key}.high_pct"),
                        format!("percentiles must satisfy 0 <= low_pct < high_pct <= 100, not {lo} and {hi}"),
                    ));
                }
            }
            ScalingMethod::Range => {
                stray("low_pct", s.low_pct.is_some())?;
                stray("high_pct", s.high_pct.is_some())?;
                match (s.min, s.max) {
                    (Some(lo), Some(hi)) if lo < hi => {}
                    (Some(lo), Some(hi)) => {
                        return Err(self.invalid(format!("{key}.max"), format!("{hi} must be above min ({lo})")))
                    }
                    _ => return Err(self.invalid(format!("{key}.min"), "method \"range\" needs both min and max")),
                }
            }
        }
        Ok(())
    }
}
