//! Labelled query sets: where each query photo was taken and from what height. Readers for hevpr's CSV
//! (what `hevpr synth-queries` writes), VPR-methods-evaluation folders, the HE-VPR datasets' file names
//! (GEStudio, MHFlight), UAV-VisLoc's CSV, VPAir's poses, AerialVL's names and folders of geotagged
//! photos (`formats`).

use super::formats::{self, PhotoLabels};
use crate::error::{FileError, FileProblem};
use crate::levels::MAX_HEIGHT_M;
use crate::units::{Degrees, Epsg, Metres};
use std::path::{Path, PathBuf};

/// A query set's layout.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum QueryFormat {
    /// A CSV file for hevpr's columns or UAV-VisLoc's, a folder for VPR-methods-evaluation names.
    Auto,
    /// `image, lat, lon` or `image, x, y, epsg`, then `height_m`, optional `yaw_deg`.
    Csv,
    /// VPR-methods-evaluation: `@UTM_east@UTM_north@zone_number@zone_letter@lat@lon@...@height@...@.jpg`.
    Vpr,
    /// GEStudio: `@..@lat@lon@alt@...`.
    Gestudio,
    /// MHFlight: `@..@lon@lat@alt@...`.
    Mhflight,
    /// UAV-VisLoc: `num, filename, date, lat, lon, height, ...`; images beside the CSV or in `drone/`.
    Visloc,
    /// VPAir: `poses.csv` of `filename, lat, lon, altitude, ...`; images beside it or in `queries/`.
    Vpair,
    /// AerialVL: `@Longitude@Latitude@.png` or `@UTCTimeStamp@Longitude@Latitude@.png`.
    Aerialvl,
    /// A folder of geotagged photos: each photo's GPS, height above take-off and heading.
    Photos,
    /// A flight: its frames and its CSV with a time column (`image, time_s, x, y, epsg`), tracked.
    Flight,
}

crate::choices!(QueryFormat {
    Auto => "auto": "a CSV's kind by its header; a folder by its file names, else as geotagged photos",
    Csv => "csv": "image, lat, lon or image, x, y, epsg, then height_m, optional yaw_deg",
    Vpr => "vpr": "VPR-methods-evaluation file names",
    Gestudio => "gestudio": "GEStudio file names (@..@lat@lon@alt@...)",
    Mhflight => "mhflight": "MHFlight file names (@..@lon@lat@alt@...)",
    Visloc => "visloc": "UAV-VisLoc's CSV",
    Vpair => "vpair": "VPAir's poses.csv",
    Aerialvl => "aerialvl": "AerialVL file names (@lon@lat@.png)",
    Photos => "photos": "a folder of geotagged photos, labelled by their metadata",
    Flight => "flight": "a flight's CSV with a time column (or its folder, holding flight.csv): tracked",
});

/// By label (position, height, heading), how many queries each source gave it.
pub type LabelCount = std::collections::BTreeMap<String, std::collections::BTreeMap<String, usize>>;

/// A photo left out of a set as it was read, and why.
pub type SkippedPhoto = (PathBuf, String);

/// Where a query was taken.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub enum Position {
    LonLat { lon: Degrees, lat: Degrees },
    Projected { x: Metres, y: Metres, epsg: Epsg },
}

/// One labelled query.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct QueryRecord {
    pub image: PathBuf,
    pub position: Position,
    /// Flight height above ground, when the set records it.
    pub height: Option<Metres>,
    pub yaw: Option<Degrees>,
}

/// A query set as read.
#[derive(Debug, Clone, serde::Serialize)]
pub struct QuerySet {
    pub source: PathBuf,
    pub format: QueryFormat,
    pub queries: Vec<QueryRecord>,
    /// Photos left out as the set was read (no position), with the reason.
    pub skipped: Vec<SkippedPhoto>,
    /// Which field gave each label, by label, with its count of queries.
    pub labels: LabelCount,
}

/// A problem with a query set, naming the file (and line or field).
#[derive(Debug, thiserror::Error)]
pub enum QueryError {
    #[error(transparent)]
    File(#[from] FileError),
    /// A VPR-methods-evaluation name whose UTM zone letter is not a letter, and no zone was given.
    #[error("{}: file name: field 4 (UTM zone letter): {field:?} is not a letter; give the zone", path.display())]
    NoZone { path: PathBuf, field: String },
}

impl QueryError {
    /// What the user can change to get past this error.
    pub fn remedy(&self) -> Option<crate::error::Remedy> {
        match self {
            QueryError::NoZone { .. } => Some(crate::error::Remedy::Set(crate::error::Setting::Zone)),
            _ => None,
        }
    }
}

const IMAGE_EXTENSIONS: [&str; 5] = ["jpg", "jpeg", "png", "tif", "tiff"];

pub(super) fn is_image(p: &Path) -> bool {
    p.extension()
        .and_then(|e| e.to_str())
        .is_some_and(|e| IMAGE_EXTENSIONS.contains(&e.to_ascii_lowercase().as_str()))
}

/// Reads a query set. `zone` gives the UTM zone of VPR names that lack one (or overrides theirs).
pub fn read(path: &Path, format: QueryFormat, zone: Option<Epsg>) -> Result<QuerySet, QueryError> {
    read_with(path, format, zone, &PhotoLabels::default())
}

/// [`read`], with `labels` for what geotagged photos (and sets without heights) do not say.
/// The flight CSV a query set names: with `Flight`, or `Auto` and a CSV with a time column (or a
/// folder holding such a flight.csv); `None` for other sets.
pub fn flight_csv(path: &Path, format: QueryFormat) -> Result<Option<std::path::PathBuf>, QueryError> {
    let csv = if path.is_dir() {
        path.join(super::flight::FLIGHT_CSV)
    } else {
        path.to_path_buf()
    };
    match format {
        QueryFormat::Flight if super::track::is_flight_csv(&csv) => Ok(Some(csv)),
        QueryFormat::Flight => Err(QueryError::file(
            &csv,
            "not a flight's CSV: it needs image and time_s columns",
        )),
        QueryFormat::Auto if super::track::is_flight_csv(&csv) => Ok(Some(csv)),
        _ => Ok(None),
    }
}

pub fn read_with(
    path: &Path,
    format: QueryFormat,
    zone: Option<Epsg>,
    labels: &PhotoLabels,
) -> Result<QuerySet, QueryError> {
    if !path.exists() {
        return Err(QueryError::file(path, "no such file or folder"));
    }
    let format = match format {
        QueryFormat::Auto if path.is_dir() => folder_format(path)?,
        QueryFormat::Auto => {
            let header = csv_header(path)?;
            let has = |c: &str| header.iter().any(|h| h == c);
            if has("filename") && has("num") {
                QueryFormat::Visloc
            } else if has("filename") && has("altitude") {
                QueryFormat::Vpair
            } else {
                QueryFormat::Csv
            }
        }
        f => f,
    };
    let mut skipped = Vec::new();
    let mut counted = None;
    let queries = match format {
        QueryFormat::Csv => read_csv(path)?,
        QueryFormat::Visloc => read_visloc(path)?,
        QueryFormat::Vpair => formats::read_vpair(path, labels.height_m)?,
        QueryFormat::Photos => {
            let (q, s, c) = formats::read_photos(path, labels)?;
            skipped = s;
            counted = Some(c);
            q
        }
        QueryFormat::Aerialvl => {
            need_folder(path, format)?;
            let files = formats::images_in(path)?;
            files
                .iter()
                .map(|f| formats::parse_aerialvl(f, labels.height_m))
                .collect::<Result<_, _>>()?
        }
        QueryFormat::Vpr | QueryFormat::Gestudio | QueryFormat::Mhflight => read_folder(path, format, zone)?,
        QueryFormat::Flight => {
            return Err(QueryError::file(
                path,
                "a flight is evaluated by tracking its frames (eval::track), not as separate queries",
            ))
        }
        QueryFormat::Auto => unreachable!("resolved above"),
    };
    if queries.is_empty() {
        let why = match skipped.first() {
            Some((p, e)) => format!("holds no queries ({} skipped; {}: {e})", skipped.len(), p.display()),
            None => "holds no queries".to_string(),
        };
        return Err(QueryError::file(path, why));
    }
    let labels = counted.unwrap_or_else(|| label_count(format, &queries));
    Ok(QuerySet {
        source: path.to_path_buf(),
        format,
        queries,
        skipped,
        labels,
    })
}

/// A folder's format by its first image's name: VPR-methods-evaluation's, else AerialVL's, else a
/// folder of geotagged photos.
fn folder_format(dir: &Path) -> Result<QueryFormat, QueryError> {
    let files = formats::images_in(dir)?;
    let Some(first) = files.first() else {
        return Ok(QueryFormat::Vpr);
    };
    if parse_name(first, QueryFormat::Vpr, None).is_ok()
        || matches!(
            parse_name(first, QueryFormat::Vpr, None),
            Err(QueryError::NoZone { .. })
        )
    {
        Ok(QueryFormat::Vpr)
    } else if formats::parse_aerialvl(first, None).is_ok() {
        Ok(QueryFormat::Aerialvl)
    } else {
        Ok(QueryFormat::Photos)
    }
}

/// Each label's source in a set whose format names them.
fn label_count(format: QueryFormat, queries: &[QueryRecord]) -> LabelCount {
    let (position, height, heading) = match format {
        QueryFormat::Csv => ("CSV lat, lon or x, y, epsg", "CSV height_m", "CSV yaw_deg"),
        QueryFormat::Visloc => ("CSV lat, lon", "CSV height", "CSV phi1"),
        QueryFormat::Vpair => ("poses.csv lat, lon", "given", "none"),
        QueryFormat::Aerialvl => ("file name", "given", "AerialVL's frames face east"),
        _ => ("file name", "file name", "none"),
    };
    let mut out = LabelCount::new();
    let n = queries.len();
    out.entry("position".into()).or_default().insert(position.into(), n);
    let heights = queries.iter().filter(|q| q.height.is_some()).count();
    let yaws = queries.iter().filter(|q| q.yaw.is_some()).count();
    for (label, source, k) in [("height", height, heights), ("heading", heading, yaws)] {
        let e = out.entry(label.into()).or_default();
        if k > 0 {
            e.insert(source.into(), k);
        }
        if k < n {
            e.insert("none".into(), n - k);
        }
    }
    out
}

fn need_folder(dir: &Path, format: QueryFormat) -> Result<(), QueryError> {
    if dir.is_dir() {
        Ok(())
    } else {
        Err(QueryError::file(
            dir,
            format!("{format:?} query sets are folders of images"),
        ))
    }
}

fn csv_reader(path: &Path) -> Result<csv::Reader<std::fs::File>, QueryError> {
    csv::ReaderBuilder::new()
        .trim(csv::Trim::All)
        .from_path(path)
        .map_err(|e| QueryError::file(path, e))
}

/// A CSV's rows, for the readers beside this module's.
pub(super) fn csv_rows(path: &Path) -> Result<Rows, QueryError> {
    Rows::open(path)
}

fn csv_header(path: &Path) -> Result<Vec<String>, QueryError> {
    let mut r = csv_reader(path)?;
    let h = r.headers().map_err(|e| QueryError::file(path, e))?;
    Ok(h.iter().map(|s| s.to_ascii_lowercase()).collect())
}

/// Rows of a CSV as (line, field getter by column name).
pub(super) struct Rows {
    path: PathBuf,
    columns: Vec<String>,
    pub(super) records: Vec<(u64, csv::StringRecord)>,
}

impl Rows {
    fn open(path: &Path) -> Result<Rows, QueryError> {
        let columns = csv_header(path)?;
        let mut records = Vec::new();
        for r in csv_reader(path)?.records() {
            let r = r.map_err(|e| QueryError::file(path, e))?;
            let line = r.position().map_or(0, |p| p.line());
            records.push((line, r));
        }
        Ok(Rows {
            path: path.to_path_buf(),
            columns,
            records,
        })
    }

    fn has(&self, name: &str) -> bool {
        self.columns.iter().any(|c| c == name)
    }

    pub(super) fn need(&self, names: &[&str]) -> Result<(), QueryError> {
        for n in names {
            if !self.has(n) {
                return Err(QueryError::file(
                    &self.path,
                    format!("header: no `{n}` column (the columns are {})", self.columns.join(", ")),
                ));
            }
        }
        Ok(())
    }

    fn text<'r>(&self, row: &'r (u64, csv::StringRecord), name: &str) -> Result<&'r str, QueryError> {
        let i = self.columns.iter().position(|c| c == name).expect("checked by need");
        match row.1.get(i) {
            Some(v) if !v.is_empty() => Ok(v),
            _ => Err(QueryError::file(&self.path, format!("line {}: {name}: empty", row.0))),
        }
    }

    fn optional<'r>(&self, row: &'r (u64, csv::StringRecord), name: &str) -> Option<&'r str> {
        let i = self.columns.iter().position(|c| c == name)?;
        row.1.get(i).filter(|v| !v.is_empty())
    }

    /// The image `filename` names: beside the CSV in `dir`, else in its `subfolder`.
    pub(super) fn image(
        &self,
        row: &(u64, csv::StringRecord),
        dir: &Path,
        subfolder: &str,
    ) -> Result<PathBuf, QueryError> {
        let name = self.text(row, "filename")?;
        let beside = dir.join(name);
        Ok(if beside.exists() {
            beside
        } else {
            dir.join(subfolder).join(name)
        })
    }

    /// The row's `lon` and `lat`, checked.
    pub(super) fn lonlat(&self, row: &(u64, csv::StringRecord)) -> Result<Position, QueryError> {
        Ok(Position::LonLat {
            lon: Degrees(self.number(row, "lon", LON)?),
            lat: Degrees(self.number(row, "lat", LAT)?),
        })
    }

    fn number(&self, row: &(u64, csv::StringRecord), name: &str, range: (f64, f64)) -> Result<f64, QueryError> {
        let t = self.text(row, name)?;
        self.parse(row.0, name, t, range)
    }

    fn parse(&self, line: u64, name: &str, t: &str, range: (f64, f64)) -> Result<f64, QueryError> {
        let v: f64 = t
            .parse()
            .map_err(|_| QueryError::file(&self.path, format!("line {line}: {name}: {t:?} is not a number")))?;
        if !v.is_finite() || v < range.0 || v > range.1 {
            return Err(QueryError::file(
                &self.path,
                format!("line {line}: {name}: {v} is outside [{}, {}]", range.0, range.1),
            ));
        }
        Ok(v)
    }
}

pub(super) const LAT: (f64, f64) = (-90.0, 90.0);
pub(super) const LON: (f64, f64) = (-180.0, 180.0);
const ANY: (f64, f64) = (f64::MIN, f64::MAX);
pub(super) const HEIGHT: (f64, f64) = (0.0, MAX_HEIGHT_M.0);

fn read_csv(path: &Path) -> Result<Vec<QueryRecord>, QueryError> {
    let rows = Rows::open(path)?;
    rows.need(&["image", "height_m"])?;
    // Projected coordinates are exact where both kinds are given; the geographic ones must then agree.
    let lonlat = !(rows.has("x") && rows.has("y") && rows.has("epsg"));
    let both = !lonlat && rows.has("lat") && rows.has("lon");
    if lonlat {
        rows.need(&["lat", "lon"]).map_err(|_| {
            QueryError::file(
                path,
                "header: needs `lat` and `lon`, or `x`, `y` and `epsg`, besides `image` and `height_m`",
            )
        })?;
    }
    let dir = path.parent().unwrap_or(Path::new("."));
    let mut out = Vec::new();
    let mut stated_lonlat = Vec::new();
    let mut known_crs: Vec<u32> = Vec::new();
    for row in &rows.records {
        let position = if lonlat {
            Position::LonLat {
                lon: Degrees(rows.number(row, "lon", LON)?),
                lat: Degrees(rows.number(row, "lat", LAT)?),
            }
        } else {
            let e = rows.text(row, "epsg")?;
            let code = e.trim_start_matches("EPSG:").trim_start_matches("epsg:");
            let line = row.0;
            let epsg = code
                .parse::<u32>()
                .ok()
                .filter(|&c| known_crs.contains(&c) || crate::imagery::srs_from_epsg(Epsg(c)).is_ok())
                .ok_or_else(|| QueryError::file(path, format!("line {line}: epsg: {e:?} is not a known EPSG code")))?;
            if !known_crs.contains(&epsg) {
                known_crs.push(epsg);
            }
            if both {
                let lon = rows.number(row, "lon", LON)?;
                let lat = rows.number(row, "lat", LAT)?;
                stated_lonlat.push((out.len(), line, (lon, lat)));
            }
            Position::Projected {
                x: Metres(rows.number(row, "x", ANY)?),
                y: Metres(rows.number(row, "y", ANY)?),
                epsg: Epsg(epsg),
            }
        };
        let yaw = match rows.optional(row, "yaw_deg") {
            Some(t) => Some(Degrees(rows.parse(row.0, "yaw_deg", t, (-360.0, 360.0))?)),
            None => None,
        };
        out.push(QueryRecord {
            image: dir.join(rows.text(row, "image")?),
            position,
            height: Some(Metres(rows.number(row, "height_m", HEIGHT)?)),
            yaw,
        });
    }
    check_lonlat_agrees(path, &out, &stated_lonlat)?;
    Ok(out)
}

/// How far a row's `lat`/`lon` may lie from its `x`/`y` (the CSV's decimals, not a second position).
const AGREEMENT_M: f64 = 5.0;

/// Each row's stated `lat`/`lon` (row index, line, (lon, lat)) against its projected position.
fn check_lonlat_agrees(
    path: &Path,
    queries: &[QueryRecord],
    stated: &[(usize, u64, (f64, f64))],
) -> Result<(), QueryError> {
    for &(i, line, (lon, lat)) in stated {
        let Position::Projected { x, y, epsg } = queries[i].position else {
            continue;
        };
        let at = crate::imagery::transform_points(Epsg::WGS84, epsg, &[(lon, lat)], path)
            .map_err(|e| QueryError::file(path, format!("line {line}: lat/lon: {e}")))?[0];
        let off = (at.0 - x.0).hypot(at.1 - y.0);
        if off > AGREEMENT_M {
            return Err(QueryError::file(
                path,
                format!(
                    "line {line}: lat {lat}, lon {lon} lie {off:.0} m from x {}, y {} in {epsg}; the columns must describe one position",
                    x.0, y.0
                ),
            ));
        }
    }
    Ok(())
}

fn read_visloc(path: &Path) -> Result<Vec<QueryRecord>, QueryError> {
    let rows = Rows::open(path)?;
    rows.need(&["filename", "lat", "lon", "height"])?;
    let dir = path.parent().unwrap_or(Path::new("."));
    let mut out = Vec::new();
    for row in &rows.records {
        out.push(QueryRecord {
            image: rows.image(row, dir, "drone")?,
            position: rows.lonlat(row)?,
            height: Some(Metres(rows.number(row, "height", HEIGHT)?)),
            // Phi1 is the dataset's flight yaw, degrees clockwise from north.
            yaw: match rows.optional(row, "phi1") {
                Some(t) => Some(Degrees(rows.parse(row.0, "phi1", t, (-360.0, 360.0))?)),
                None => None,
            },
        });
    }
    Ok(out)
}

fn read_folder(dir: &Path, format: QueryFormat, zone: Option<Epsg>) -> Result<Vec<QueryRecord>, QueryError> {
    need_folder(dir, format)?;
    let files = formats::images_in(dir)?;
    files.iter().map(|f| parse_name(f, format, zone)).collect()
}

/// Field `i` of an @-separated file name as a number in `range`, or an error naming it (and `format`,
/// the naming expected).
pub(super) fn name_field(
    file: &Path,
    fields: &[&str],
    i: usize,
    what: &str,
    range: (f64, f64),
    format: QueryFormat,
) -> Result<f64, QueryError> {
    let t = fields.get(i).copied().unwrap_or_default();
    let v: f64 = t.parse().map_err(|_| {
        QueryError::file(
            file,
            format!("file name: field {i} ({what}): {t:?} is not a number (the {format:?} naming is expected)"),
        )
    })?;
    if !(range.0..=range.1).contains(&v) {
        return Err(QueryError::file(
            file,
            format!(
                "file name: field {i} ({what}): {v} is outside [{}, {}]",
                range.0, range.1
            ),
        ));
    }
    Ok(v)
}

/// The query a file name describes.
pub fn parse_name(file: &Path, format: QueryFormat, zone: Option<Epsg>) -> Result<QueryRecord, QueryError> {
    let name = file.file_name().and_then(|n| n.to_str()).unwrap_or_default();
    let fields: Vec<&str> = name.split('@').collect();
    let num = |i: usize, what: &str, range: (f64, f64)| name_field(file, &fields, i, what, range, format);
    if fields.len() < 5 || !fields[0].is_empty() {
        return Err(QueryError::file(
            file,
            format!("file name: not @-separated fields starting with @ (the {format:?} naming is expected)"),
        ));
    }
    let (position, height) = match format {
        QueryFormat::Vpr => {
            let epsg = match zone {
                Some(z) => z,
                None => {
                    let number = num(3, "UTM zone number", (1.0, 60.0))?;
                    let letter = fields[4].chars().next().unwrap_or(' ').to_ascii_uppercase();
                    if !letter.is_ascii_alphabetic() {
                        return Err(QueryError::NoZone {
                            path: file.to_path_buf(),
                            field: fields[4].to_string(),
                        });
                    }
                    Epsg(if letter >= 'N' { 32600 } else { 32700 } + number as u32)
                }
            };
            let position = Position::Projected {
                x: Metres(num(1, "UTM east", ANY)?),
                y: Metres(num(2, "UTM north", ANY)?),
                epsg,
            };
            // Field 12 is the height in the convention; many sets leave it empty.
            let height = match fields.get(12).filter(|t| !t.is_empty()) {
                Some(_) => Some(Metres(num(12, "height", HEIGHT)?)),
                None => None,
            };
            (position, height)
        }
        QueryFormat::Gestudio | QueryFormat::Mhflight => {
            let (lat_i, lon_i) = if format == QueryFormat::Gestudio {
                (2, 3)
            } else {
                (3, 2)
            };
            let position = Position::LonLat {
                lon: Degrees(num(lon_i, "longitude", LON)?),
                lat: Degrees(num(lat_i, "latitude", LAT)?),
            };
            (position, Some(Metres(num(4, "altitude", HEIGHT)?)))
        }
        _ => unreachable!("folder formats only"),
    };
    Ok(QueryRecord {
        image: file.to_path_buf(),
        position,
        height,
        yaw: None,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_of_each_convention() {
        let q = parse_name(
            Path::new("@0543256.96@4178906.70@10@S@037.75643@-122.50731@x@@@@@250@@@.jpg"),
            QueryFormat::Vpr,
            None,
        )
        .unwrap();
        assert_eq!(
            q.position,
            Position::Projected {
                x: Metres(543256.96),
                y: Metres(4178906.70),
                epsg: Epsg(32610)
            }
        );
        assert_eq!(q.height, Some(Metres(250.0)));
        let q = parse_name(Path::new("@100@200@x@S@@@@@@@@@@@.png"), QueryFormat::Vpr, None);
        assert!(q
            .unwrap_err()
            .to_string()
            .contains("field 3 (UTM zone number): \"x\" is not a number"));
        let q = parse_name(Path::new("@100@200@18@@@@@@@@@@@@.png"), QueryFormat::Vpr, None);
        assert!(q.unwrap_err().to_string().contains("field 4 (UTM zone letter)"));
        let g = parse_name(Path::new("@7@36.1@120.3@450@x@.jpg"), QueryFormat::Gestudio, None).unwrap();
        let m = parse_name(Path::new("@7@120.3@36.1@450@x@.jpg"), QueryFormat::Mhflight, None).unwrap();
        assert_eq!(g.position, m.position);
        assert_eq!(g.height, Some(Metres(450.0)));
        let e = parse_name(Path::new("@7@36.1@x@450@.jpg"), QueryFormat::Gestudio, None).unwrap_err();
        assert!(
            e.to_string().contains("field 3 (longitude): \"x\" is not a number"),
            "{e}"
        );
    }
}
