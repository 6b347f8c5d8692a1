//! The recipe: one TOML file that says which imagery, camera, height range, tiling, height database,
//! encoder and output make a map database. Parsing checks every key; paths resolve against the recipe's
//! own directory.

pub mod edit;
mod validate;

pub use edit::{ImageryEdit, RecipeEdit};

use crate::camera::Camera;
use crate::choice::{DescriptorDtype, PrecisionChoice, RealismLevel};
use crate::levels::{plan_levels, Level};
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
    pub refine: RefineSpec,
    pub self_check: SelfCheckSpec,
    pub index: IndexSection,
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
    #[serde(default)]
    refine: RefineSpec,
    #[serde(default)]
    self_check: SelfCheckSpec,
    #[serde(default)]
    index: IndexSection,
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

/// `[refine]`: the map the database keeps, which lookups fit photos to for a position and a heading.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RefineSpec {
    /// Keep the map (default); without it lookups answer with tiles only.
    #[serde(default = "default_map")]
    pub map: bool,
    /// The map's pixel on the ground in metres, where coarser than the finest source's (a cap on its
    /// size); default the finest source's.
    pub gsd_m: Option<f64>,
}

impl Default for RefineSpec {
    fn default() -> Self {
        RefineSpec {
            map: default_map(),
            gsd_m: None,
        }
    }
}

fn default_map() -> bool {
    true
}

/// `[self_check]`: the simulated photos a database measures itself on at the end of `build` and
/// `update`, to choose its lookup defaults and fit its confidence calibration.
#[derive(Debug, Clone, Copy, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SelfCheckSpec {
    /// Photos simulated from the database's own imagery; 0 turns the check off.
    #[serde(default = "default_check_photos")]
    pub photos: usize,
    #[serde(default)]
    pub seed: u64,
    /// How far they differ from the map.
    #[serde(default = "default_check_realism")]
    pub realism: RealismLevel,
}

/// The photos a self-check simulates unless the recipe says otherwise.
pub const DEFAULT_CHECK_PHOTOS: usize = 200;
/// The most photos a self-check may simulate.
pub const MAX_CHECK_PHOTOS: usize = 10_000;

impl Default for SelfCheckSpec {
    fn default() -> Self {
        SelfCheckSpec {
            photos: default_check_photos(),
            seed: 0,
            realism: default_check_realism(),
        }
    }
}

fn default_check_photos() -> usize {
    DEFAULT_CHECK_PHOTOS
}

fn default_check_realism() -> RealismLevel {
    RealismLevel::Mild
}

/// `[index]`: the place index lookups search: every full descriptor (`exact`), or product-quantisation
/// codes learned from the database's own descriptors (`pq`, `ivf-pq`), their short list re-ranked exactly.
#[derive(Debug, Clone, Copy, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct IndexSection {
    #[serde(default)]
    pub kind: crate::choice::IndexKind,
    /// Code bytes per tile; must divide the place descriptor's dimensions.
    #[serde(default = "default_index_bytes")]
    pub bytes_per_tile: usize,
    /// Inverted lists of `ivf-pq`; default from the tile count.
    pub lists: Option<usize>,
    #[serde(default)]
    pub seed: u64,
}

impl Default for IndexSection {
    fn default() -> Self {
        IndexSection {
            kind: crate::choice::IndexKind::Exact,
            bytes_per_tile: default_index_bytes(),
            lists: None,
            seed: 0,
        }
    }
}

impl IndexSection {
    /// The spec for a database of `tiles`.
    pub fn spec(&self, tiles: usize) -> crate::quantise::IndexSpec {
        crate::quantise::IndexSpec {
            kind: self.kind,
            bytes_per_tile: self.bytes_per_tile,
            lists: self
                .lists
                .unwrap_or_else(|| crate::quantise::IndexSpec::lists_for(tiles)),
            seed: self.seed,
        }
        .normalised()
    }
}

fn default_index_bytes() -> usize {
    crate::quantise::IndexSpec::DEFAULT_BYTES_PER_TILE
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
            refine: raw.refine,
            self_check: raw.self_check,
            index: raw.index,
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

pub(super) fn is_iso_date(s: &str) -> bool {
    let b = s.as_bytes();
    if b.len() != 10 || b[4] != b'-' || b[7] != b'-' {
        return false;
    }
    let num = |r: std::ops::Range<usize>| s[r].parse::<u32>().ok();
    matches!((num(0..4), num(5..7), num(8..10)), (Some(_), Some(m), Some(d)) if (1..=12).contains(&m) && (1..=31).contains(&d))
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
