//! The recipe: one TOML file that says which imagery, camera, height range, tiling, height database,
//! encoder and output make a map database. Parsing checks every key; paths resolve against the recipe's
//! own directory.

use crate::camera::Camera;
use crate::encoder::PrecisionChoice;
use crate::levels::{plan_levels, Level, MAX_FOOTPRINT_M, MAX_HEIGHT_M};
use crate::shards::DescriptorDtype;
use crate::units::{Degrees, Epsg, Metres, Pixels};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// A recipe that failed to load, naming the file and the key.
#[derive(Debug, thiserror::Error)]
pub enum RecipeError {
    /// The file could not be read.
    #[error("{}: {source}", path.display())]
    Read {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    /// The TOML is malformed, has an unknown key, misses a key or has a value of the wrong type.
    #[error("{}: {message}", path.display())]
    Syntax { path: PathBuf, message: String },
    /// A key holds a value that is impossible.
    #[error("{}: {key}: {problem}", path.display())]
    Invalid {
        path: PathBuf,
        key: String,
        problem: String,
    },
}

/// The parsed, validated recipe.
#[derive(Debug, Clone, Serialize)]
pub struct Recipe {
    /// The recipe file itself.
    pub path: PathBuf,
    /// The TOML text as read, kept for provenance.
    pub text: String,
    pub area: AreaSpec,
    pub imagery: Vec<ImagerySpec>,
    pub camera: CameraSpec,
    pub levels: LevelsSpec,
    pub tiles: TilesSpec,
    pub height_database: HeightDatabaseSpec,
    pub encoder: EncoderSpec,
    pub output: Option<OutputSpec>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawRecipe {
    area: AreaSpec,
    imagery: Vec<ImagerySpec>,
    camera: CameraSpec,
    levels: LevelsSpec,
    #[serde(default)]
    tiles: TilesSpec,
    #[serde(default)]
    height_database: HeightDatabaseSpec,
    #[serde(default)]
    encoder: EncoderSpec,
    output: Option<OutputSpec>,
}

/// `[area]`: the mission area and the metric CRS it is planned in.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AreaSpec {
    pub name: String,
    /// `auto` (the UTM zone of the imagery centre) or `EPSG:NNNN` of a metric CRS.
    #[serde(default = "default_crs")]
    pub crs: CrsChoice,
    /// `[min_x, min_y, max_x, max_y]` in metres in the area's CRS.
    pub bbox: Option<[f64; 4]>,
    /// A GeoJSON file (RFC 7946, longitude/latitude) with the polygon(s) of the mission area.
    pub polygon: Option<PathBuf>,
}

fn default_crs() -> CrsChoice {
    CrsChoice::Auto
}

/// The planning CRS as the recipe names it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CrsChoice {
    /// The WGS 84 / UTM zone of the imagery centre.
    Auto,
    /// A given EPSG code (checked to be projected in metres when the imagery opens).
    Epsg(Epsg),
}

impl Serialize for CrsChoice {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        match self {
            CrsChoice::Auto => s.serialize_str("auto"),
            CrsChoice::Epsg(e) => s.serialize_str(&e.to_string()),
        }
    }
}

impl<'de> Deserialize<'de> for CrsChoice {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        let text = String::deserialize(d)?;
        if text.eq_ignore_ascii_case("auto") {
            return Ok(CrsChoice::Auto);
        }
        let code = text
            .strip_prefix("EPSG:")
            .or_else(|| text.strip_prefix("epsg:"))
            .and_then(|c| c.parse::<u32>().ok())
            .ok_or_else(|| {
                serde::de::Error::custom(format!("crs must be \"auto\" or \"EPSG:<code>\", not {text:?}"))
            })?;
        Ok(CrsChoice::Epsg(Epsg(code)))
    }
}

/// `[[imagery]]`: one georeferenced raster; later entries lie on top of earlier ones.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ImagerySpec {
    /// Any raster GDAL opens; relative to the recipe file.
    pub path: PathBuf,
    /// 1-based band numbers: three (red, green, blue) or one (grey). Default: 1, 2, 3 (or 1 for a
    /// single-band raster).
    pub bands: Option<Vec<usize>>,
    /// The name recorded as the tile's source; default the file stem.
    pub name: Option<String>,
    /// Acquisition date, `YYYY-MM-DD`.
    pub date: Option<String>,
    /// How values become 8-bit; default: none for 8-bit data, a 2-98 percentile stretch otherwise.
    pub scaling: Option<ScalingSpec>,
}

impl ImagerySpec {
    /// The name recorded for provenance.
    pub fn display_name(&self) -> String {
        self.name.clone().unwrap_or_else(|| {
            self.path
                .file_stem()
                .map(|s| s.to_string_lossy().into_owned())
                .unwrap_or_else(|| self.path.display().to_string())
        })
    }
}

/// `[imagery.scaling]`.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ScalingSpec {
    pub method: ScalingMethod,
    /// Lower percentile for `percentile` (default 2).
    pub low_pct: Option<f64>,
    /// Upper percentile for `percentile` (default 98).
    pub high_pct: Option<f64>,
    /// Value mapped to 0 for `range`.
    pub min: Option<f64>,
    /// Value mapped to 255 for `range`.
    pub max: Option<f64>,
}

/// How source values map to 8 bits.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ScalingMethod {
    /// Values are used as they are, clamped to 0..255.
    None,
    /// A linear stretch between two percentiles of each band, computed once per source.
    Percentile,
    /// A linear stretch between a fixed `min` and `max`.
    Range,
}

/// `[camera]`: a nadir pinhole camera.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CameraSpec {
    pub width_px: f64,
    pub height_px: f64,
    pub focal_px: Option<f64>,
    pub hfov_deg: Option<f64>,
}

/// The most height levels a recipe may make: each level is a sub-database, and the height stage
/// searches them all.
pub const MAX_LEVELS: usize = 1000;

/// `[levels]`: the flight-height range.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LevelsSpec {
    pub min_height_m: f64,
    pub max_height_m: f64,
    #[serde(default = "default_interval")]
    pub interval_m: f64,
}

fn default_interval() -> f64 {
    50.0
}

/// `[tiles]`: the grid of map tiles in each level.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TilesSpec {
    /// Grid step in metres.
    pub stride_m: Option<f64>,
    /// Grid step as a fraction of the tile side (default 0.5 when neither is given).
    pub stride_fraction: Option<f64>,
    /// Tiles with less than this fraction of valid pixels are dropped.
    #[serde(default = "default_min_valid")]
    pub min_valid_fraction: f64,
    /// Side of the stored tile in pixels.
    #[serde(default = "default_input_px")]
    pub input_px: u32,
}

impl Default for TilesSpec {
    fn default() -> Self {
        TilesSpec {
            stride_m: None,
            stride_fraction: None,
            min_valid_fraction: default_min_valid(),
            input_px: default_input_px(),
        }
    }
}

fn default_min_valid() -> f64 {
    0.9
}

fn default_input_px() -> u32 {
    224
}

/// `[height_database]`: the compact database the height branch retrieves from.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct HeightDatabaseSpec {
    #[serde(default = "default_samples")]
    pub samples_per_level: u32,
    #[serde(default)]
    pub seed: u64,
}

impl Default for HeightDatabaseSpec {
    fn default() -> Self {
        HeightDatabaseSpec {
            samples_per_level: default_samples(),
            seed: 0,
        }
    }
}

fn default_samples() -> u32 {
    100
}

/// `[encoder]`: which weights encode the tiles and how descriptors are stored.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EncoderSpec {
    /// A weights file (relative to the recipe) or the name `default`.
    #[serde(default = "default_weights")]
    pub weights: String,
    /// Storage type of descriptors.
    #[serde(default)]
    pub dtype: DescriptorDtype,
    /// Images per encoder batch.
    #[serde(default = "default_batch")]
    pub batch_size: usize,
    /// The encoder's arithmetic; `hevpr build --precision` overrides it.
    #[serde(default)]
    pub precision: PrecisionChoice,
}

impl Default for EncoderSpec {
    fn default() -> Self {
        EncoderSpec {
            weights: default_weights(),
            dtype: DescriptorDtype::default(),
            batch_size: 16,
            precision: PrecisionChoice::default(),
        }
    }
}

fn default_weights() -> String {
    "default".into()
}

fn default_batch() -> usize {
    16
}

/// `[output]`: where the database is written.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OutputSpec {
    pub path: PathBuf,
}

impl Recipe {
    /// Reads, parses and validates a recipe file.
    pub fn load(path: &Path) -> Result<Recipe, RecipeError> {
        let text = std::fs::read_to_string(path).map_err(|source| RecipeError::Read {
            path: path.to_path_buf(),
            source,
        })?;
        Recipe::parse(path, &text)
    }

    /// Parses and validates recipe text; `path` names the file in errors and anchors relative paths.
    pub fn parse(path: &Path, text: &str) -> Result<Recipe, RecipeError> {
        let raw: RawRecipe = toml::from_str(text).map_err(|e| RecipeError::Syntax {
            path: path.to_path_buf(),
            message: match e.span() {
                Some(span) => {
                    let before = &text[..span.start.min(text.len())];
                    let line = before.matches('\n').count() + 1;
                    let column = before.len() - before.rfind('\n').map_or(0, |i| i + 1) + 1;
                    format!("line {line}, column {column}: {}", e.message().trim_end())
                }
                None => e.message().trim_end().to_string(),
            },
        })?;
        let base = path.parent().unwrap_or(Path::new(""));
        let mut recipe = Recipe {
            path: path.to_path_buf(),
            text: text.to_string(),
            area: raw.area,
            imagery: raw.imagery,
            camera: raw.camera,
            levels: raw.levels,
            tiles: raw.tiles,
            height_database: raw.height_database,
            encoder: raw.encoder,
            output: raw.output,
        };
        recipe.validate()?;
        for img in &mut recipe.imagery {
            img.path = base.join(&img.path);
        }
        if let Some(p) = &mut recipe.area.polygon {
            *p = base.join(&*p);
        }
        if let Some(out) = &mut recipe.output {
            out.path = base.join(&out.path);
        }
        let weights = Path::new(&recipe.encoder.weights);
        if recipe.encoder.weights != "default" && weights.is_relative() {
            recipe.encoder.weights = base.join(weights).display().to_string();
        }
        Ok(recipe)
    }

    fn invalid(&self, key: impl Into<String>, problem: impl Into<String>) -> RecipeError {
        RecipeError::Invalid {
            path: self.path.clone(),
            key: key.into(),
            problem: problem.into(),
        }
    }

    fn validate(&self) -> Result<(), RecipeError> {
        let positive = |key: &str, v: f64| {
            if v.is_finite() && v > 0.0 {
                Ok(())
            } else {
                Err(self.invalid(key, format!("must be a positive number, not {v}")))
            }
        };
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
        let cam = &self.camera;
        positive("camera.width_px", cam.width_px)?;
        positive("camera.height_px", cam.height_px)?;
        match (cam.focal_px, cam.hfov_deg) {
            (Some(f), None) => positive("camera.focal_px", f)?,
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
        let lv = &self.levels;
        positive("levels.min_height_m", lv.min_height_m)?;
        positive("levels.interval_m", lv.interval_m)?;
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
        let t = &self.tiles;
        match (t.stride_m, t.stride_fraction) {
            (Some(_), Some(_)) => {
                return Err(self.invalid(
                    "tiles.stride_fraction",
                    "give either tiles.stride_m or tiles.stride_fraction, not both",
                ))
            }
            (Some(s), None) => positive("tiles.stride_m", s)?,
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
        if self.height_database.samples_per_level == 0 {
            return Err(self.invalid("height_database.samples_per_level", "must be at least 1"));
        }
        if self.encoder.batch_size == 0 {
            return Err(self.invalid("encoder.batch_size", "must be at least 1"));
        }
        if self.encoder.weights.trim().is_empty() {
            return Err(self.invalid("encoder.weights", "must name a weights file or `default`"));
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

    /// The camera the recipe describes.
    pub fn camera(&self) -> Camera {
        let (w, h) = (Pixels(self.camera.width_px), Pixels(self.camera.height_px));
        match (self.camera.focal_px, self.camera.hfov_deg) {
            (Some(f), _) => Camera::new(w, h, Pixels(f)),
            (None, Some(fov)) => Camera::from_hfov(w, h, Degrees(fov)),
            (None, None) => unreachable!("validated: focal_px or hfov_deg is present"),
        }
    }

    /// The height levels the recipe describes.
    pub fn levels(&self) -> Vec<Level> {
        plan_levels(
            &self.camera(),
            Metres(self.levels.min_height_m),
            Metres(self.levels.max_height_m),
            Metres(self.levels.interval_m),
        )
    }

    /// The grid step for tiles of side `side`.
    ///
    /// # Units
    /// Metres.
    pub fn stride(&self, side: Metres) -> Metres {
        match (self.tiles.stride_m, self.tiles.stride_fraction) {
            (Some(s), _) => Metres(s),
            (None, Some(f)) => Metres(side.0 * f),
            (None, None) => Metres(side.0 * 0.5),
        }
    }
}

fn is_iso_date(s: &str) -> bool {
    let b = s.as_bytes();
    if b.len() != 10 || b[4] != b'-' || b[7] != b'-' {
        return false;
    }
    let num = |r: std::ops::Range<usize>| s[r].parse::<u32>().ok();
    matches!((num(0..4), num(5..7), num(8..10)), (Some(_), Some(m), Some(d)) if (1..=12).contains(&m) && (1..=31).contains(&d))
}

/// A new raster for [`edit_imagery`]: added on top of the recipe's imagery, or replacing one source.
#[derive(Debug, Clone)]
pub struct ImageryEdit {
    /// The raster, absolute.
    pub path: PathBuf,
    /// The source (its name, or its file's stem) it replaces; `None` adds it on top.
    pub replace: Option<String>,
    /// Its acquisition date, YYYY-MM-DD.
    pub date: Option<String>,
}

/// The recipe `text` (read from `origin`, its relative paths resolving against `base_dir`) with `edit`
/// applied, every path made absolute and `[output]` dropped, as TOML text.
pub fn edit_imagery(text: &str, origin: &Path, base_dir: &Path, edit: &ImageryEdit) -> Result<String, RecipeError> {
    let syntax = |message: String| RecipeError::Syntax {
        path: origin.to_path_buf(),
        message,
    };
    let mut t: toml::Table = text.parse().map_err(|e| syntax(format!("{e}")))?;
    let absolute = |v: &mut toml::Value| {
        if let Some(s) = v.as_str() {
            let p = Path::new(s);
            if p.is_relative() {
                *v = toml::Value::String(base_dir.join(p).display().to_string());
            }
        }
    };
    if let Some(p) = t.get_mut("area").and_then(|a| a.get_mut("polygon")) {
        absolute(p);
    }
    if let Some(w) = t.get_mut("encoder").and_then(|e| e.get_mut("weights")) {
        if w.as_str() != Some("default") {
            absolute(w);
        }
    }
    t.remove("output");
    let list = t
        .get_mut("imagery")
        .and_then(|v| v.as_array_mut())
        .ok_or_else(|| syntax("no [[imagery]]".into()))?;
    for e in list.iter_mut() {
        if let Some(p) = e.get_mut("path") {
            absolute(p);
        }
    }
    let stem = |p: &str| {
        Path::new(p)
            .file_stem()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_default()
    };
    let new_path = toml::Value::String(edit.path.display().to_string());
    match &edit.replace {
        Some(name) => {
            let names: Vec<String> = list
                .iter()
                .map(|e| {
                    e.get("name")
                        .and_then(|n| n.as_str())
                        .map(String::from)
                        .unwrap_or_else(|| stem(e.get("path").and_then(|p| p.as_str()).unwrap_or("")))
                })
                .collect();
            let i = names
                .iter()
                .position(|n| n == name)
                .ok_or_else(|| RecipeError::Invalid {
                    path: origin.to_path_buf(),
                    key: "imagery".into(),
                    problem: format!("has no source named {name:?} to replace (it has {})", names.join(", ")),
                })?;
            let old = list[i]
                .as_table_mut()
                .ok_or_else(|| syntax(format!("imagery[{i}] is not a table")))?;
            old.insert("path".into(), new_path);
            old.remove("date");
            if let Some(d) = &edit.date {
                old.insert("date".into(), toml::Value::String(d.clone()));
            }
        }
        None => {
            let mut entry = toml::Table::new();
            entry.insert("path".into(), new_path);
            if let Some(d) = &edit.date {
                entry.insert("date".into(), toml::Value::String(d.clone()));
            }
            entry.insert(
                "name".into(),
                toml::Value::String(stem(&edit.path.display().to_string())),
            );
            list.push(toml::Value::Table(entry));
        }
    }
    toml::to_string(&t).map_err(|e| syntax(e.to_string()))
}

#[cfg(test)]
mod tests {
    use super::*;

    const GOOD: &str = r#"
[area]
name = "test"
[[imagery]]
path = "img.tif"
bands = [1, 2, 3]
date = "2020-05-01"
[camera]
width_px = 4000
height_px = 3000
hfov_deg = 70
[levels]
min_height_m = 100
max_height_m = 600
[tiles]
stride_fraction = 0.5
"#;

    fn parse(text: &str) -> Result<Recipe, RecipeError> {
        Recipe::parse(Path::new("dir/r.toml"), text)
    }

    #[test]
    fn parses_and_resolves_paths() {
        let r = parse(GOOD).unwrap();
        assert_eq!(r.imagery[0].path, Path::new("dir/img.tif"));
        assert_eq!(r.levels.interval_m, 50.0);
        assert_eq!(r.tiles.input_px, 224);
        assert_eq!(r.levels().len(), 10);
        assert_eq!(r.area.crs, CrsChoice::Auto);
        assert_eq!(r.encoder.dtype, DescriptorDtype::F16);
    }

    #[test]
    fn misspelt_key_names_key_and_file() {
        let text = GOOD.replace("stride_fraction", "strid_fraction");
        let msg = parse(&text).unwrap_err().to_string();
        assert!(msg.starts_with("dir/r.toml: "), "{msg}");
        assert!(msg.contains("unknown field `strid_fraction`"), "{msg}");
    }

    #[test]
    fn missing_key() {
        let text = GOOD.replace("min_height_m = 100\n", "");
        let msg = parse(&text).unwrap_err().to_string();
        assert!(msg.contains("missing field `min_height_m`"), "{msg}");
    }

    #[test]
    fn impossible_values() {
        let cases = [
            (
                GOOD.replace("max_height_m = 600", "max_height_m = 50"),
                "levels.max_height_m: 50 must be above levels.min_height_m (100)",
            ),
            (
                GOOD.replace("[levels]", "[levels]\ninterval_m = 0"),
                "levels.interval_m: must be a positive number, not 0",
            ),
            (
                GOOD.replace("hfov_deg = 70", "focal_px = -3"),
                "camera.focal_px: must be a positive number, not -3",
            ),
            (GOOD.replace("hfov_deg = 70", ""), "camera.focal_px: missing"),
            (
                GOOD.replace("[levels]", "[levels]\ninterval_m = 1e199")
                    .replace("max_height_m = 600", "max_height_m = 1e200"),
                "levels.max_height_m: the levels reach 1",
            ),
            (
                GOOD.replace("[levels]", "[levels]\ninterval_m = 500")
                    .replace("max_height_m = 600", "max_height_m = 99990"),
                "levels.max_height_m: the levels reach 100100 m in whole intervals of 500 m, above the 100000 m",
            ),
            (
                GOOD.replace("hfov_deg = 70", "focal_px = 0.001"),
                "camera.focal_px: tiles at 575 m would be 1725000000 m across, wider than the 1000000 m",
            ),
            (
                GOOD.replace("bands = [1, 2, 3]", "bands = [1, 2]"),
                "imagery[0].bands: must list 3 bands",
            ),
            (
                GOOD.replace("bands = [1, 2, 3]", "bands = [0, 1, 2]"),
                "imagery[0].bands: band numbers start at 1",
            ),
            (
                GOOD.replace("2020-05-01", "May 2020"),
                "imagery[0].date: must be YYYY-MM-DD",
            ),
            (
                GOOD.replace("stride_fraction = 0.5", "stride_fraction = 1.5"),
                "tiles.stride_fraction: must lie in (0, 1]",
            ),
            (
                GOOD.replace("[area]\nname = \"test\"", "[area]\nname = \"test\"\ncrs = \"UTM\""),
                "crs must be \"auto\" or \"EPSG:<code>\"",
            ),
        ];
        for (text, want) in cases {
            let msg = parse(&text).unwrap_err().to_string();
            assert!(msg.contains(want), "wanted {want:?} in {msg:?}");
            assert!(msg.starts_with("dir/r.toml: "), "{msg}");
        }
    }

    #[test]
    fn no_imagery() {
        let text = format!(
            "imagery = []\n{}",
            GOOD.replace(
                "[[imagery]]\npath = \"img.tif\"\nbands = [1, 2, 3]\ndate = \"2020-05-01\"\n",
                ""
            )
        );
        let msg = parse(&text).unwrap_err().to_string();
        assert!(msg.contains("imagery: at least one"), "{msg}");
    }

    #[test]
    fn scaling_checks() {
        let text = GOOD.replace(
            "date = \"2020-05-01\"",
            "[imagery.scaling]\nmethod = \"range\"\nmin = 10",
        );
        let msg = parse(&text).unwrap_err().to_string();
        assert!(
            msg.contains("imagery[0].scaling.min: method \"range\" needs both min and max"),
            "{msg}"
        );
        let text = GOOD.replace(
            "date = \"2020-05-01\"",
            "[imagery.scaling]\nmethod = \"percentile\"\nlow_pct = 50\nhigh_pct = 10",
        );
        assert!(parse(&text)
            .unwrap_err()
            .to_string()
            .contains("imagery[0].scaling.high_pct"));
        let text = GOOD.replace(
            "date = \"2020-05-01\"",
            "[imagery.scaling]\nmethod = \"percentile\"\nlow_pct = 1",
        );
        assert!(parse(&text).is_ok());
    }

    #[test]
    fn stride_choices() {
        let r = parse(GOOD).unwrap();
        assert_eq!(r.stride(Metres(200.0)), Metres(100.0));
        let r = parse(&GOOD.replace("stride_fraction = 0.5", "stride_m = 30")).unwrap();
        assert_eq!(r.stride(Metres(200.0)), Metres(30.0));
    }
}
