//! Query sets labelled by something other than hevpr's CSV: a folder of geotagged photos (the labels
//! from each photo's own metadata), VPAir's `poses.csv` and AerialVL's file names.

use super::queries::{
    csv_rows, is_image, name_field, LabelCount, Position, QueryError, QueryFormat, QueryRecord, SkippedPhoto, HEIGHT,
    LAT, LON,
};
use crate::error::FileProblem;
use crate::photo::read_meta;
use crate::units::{Degrees, Metres};
use std::path::{Path, PathBuf};

/// How a folder of geotagged photos is labelled where the photos themselves do not say.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct PhotoLabels {
    /// The flight height above the ground of every photo, before its height above take-off.
    pub height_m: Option<f64>,
    /// How far the take-off point lies above the ground the photos see, metres.
    pub takeoff_above_ground_m: f64,
}

/// The image files of a folder, sorted by name.
pub(super) fn images_in(dir: &Path) -> Result<Vec<PathBuf>, QueryError> {
    let mut files: Vec<PathBuf> = std::fs::read_dir(dir)
        .map_err(|e| QueryError::file(dir, e))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.is_file() && is_image(p))
        .collect();
    files.sort();
    Ok(files)
}

/// A folder of geotagged photos: the position from each photo's GPS (EXIF, else DJI's XMP), the
/// height from `labels.height_m`, else its height above take-off (DJI RelativeAltitude) plus
/// `labels.takeoff_above_ground_m`, the heading from its metadata. Photos without a position are
/// skipped with the reason; each label's source is counted.
pub(super) fn read_photos(
    dir: &Path,
    labels: &PhotoLabels,
) -> Result<(Vec<QueryRecord>, Vec<SkippedPhoto>, LabelCount), QueryError> {
    let mut out = Vec::new();
    let mut skipped = Vec::new();
    let mut count = LabelCount::new();
    let mut tally = |label: &str, source: &str| {
        *count
            .entry(label.to_string())
            .or_default()
            .entry(source.to_string())
            .or_default() += 1;
    };
    for file in images_in(dir)? {
        let meta = match read_meta(&file) {
            Ok(m) => m,
            Err(e) => {
                skipped.push((file, e.what));
                continue;
            }
        };
        let Some(gps) = &meta.gps else {
            let why = match meta.problems.iter().find(|p| p.contains("GPS") || p.contains("Gps")) {
                Some(p) => format!("no usable GPS position ({p})"),
                None => "no GPS position in its metadata".to_string(),
            };
            skipped.push((file, why));
            continue;
        };
        tally("position", &gps.source);
        let height = if let Some(h) = labels.height_m {
            tally("height", "given");
            Some(Metres(h))
        } else if let Some(r) = &meta.relative_altitude {
            tally("height", &r.source);
            Some(Metres(r.value.0 + labels.takeoff_above_ground_m))
        } else {
            tally("height", "none");
            None
        };
        let yaw = meta.heading().map(|h| {
            tally("heading", &h.source);
            h.value
        });
        if yaw.is_none() {
            tally("heading", "none");
        }
        out.push(QueryRecord {
            image: file,
            position: Position::LonLat {
                lon: gps.value.lon,
                lat: gps.value.lat,
            },
            height,
            yaw,
        });
    }
    Ok((out, skipped, count))
}

/// VPAir's `poses.csv`: `filename, lat, lon, altitude, ...`, images beside it or in `queries/`. The
/// altitude is above sea level, so it is no height above the ground: the height label comes from
/// `height_m` when given. VPAir's roll, pitch and yaw (NED, of the aircraft) are not read: its
/// documentation does not give their unit.
pub(super) fn read_vpair(path: &Path, height_m: Option<f64>) -> Result<Vec<QueryRecord>, QueryError> {
    let rows = csv_rows(path)?;
    rows.need(&["filename", "lat", "lon", "altitude"])?;
    let dir = path.parent().unwrap_or(Path::new("."));
    let mut out = Vec::new();
    for row in &rows.records {
        out.push(QueryRecord {
            image: rows.image(row, dir, "queries")?,
            position: rows.lonlat(row)?,
            height: height_m.map(Metres),
            yaw: None,
        });
    }
    Ok(out)
}

/// An AerialVL frame's name: `@Longitude@Latitude@.png` (its VPR queries) or
/// `@UTCTimeStamp@Longitude@Latitude@.png` (its flight sequences). AerialVL's frames face east, so each
/// gets a heading of 90 degrees; the names carry no height.
pub fn parse_aerialvl(file: &Path, height_m: Option<f64>) -> Result<QueryRecord, QueryError> {
    let name = file.file_name().and_then(|n| n.to_str()).unwrap_or_default();
    let fields: Vec<&str> = name.split('@').collect();
    let (lon_i, lat_i) = match fields.len() {
        4 => (1, 2),
        5 => (2, 3),
        _ => {
            return Err(QueryError::file(
                file,
                "file name: not AerialVL's @Longitude@Latitude@.png or @UTCTimeStamp@Longitude@Latitude@.png",
            ))
        }
    };
    let num =
        |i: usize, what: &str, range: (f64, f64)| name_field(file, &fields, i, what, range, QueryFormat::Aerialvl);
    if let Some(h) = height_m {
        if !(HEIGHT.0..=HEIGHT.1).contains(&h) {
            return Err(QueryError::file(
                file,
                format!("height: {h} m is outside [{}, {}]", HEIGHT.0, HEIGHT.1),
            ));
        }
    }
    Ok(QueryRecord {
        image: file.to_path_buf(),
        position: Position::LonLat {
            lon: Degrees(num(lon_i, "longitude", LON)?),
            lat: Degrees(num(lat_i, "latitude", LAT)?),
        },
        height: height_m.map(Metres),
        yaw: Some(Degrees(90.0)),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn aerialvl_names() {
        let q = parse_aerialvl(Path::new("@120.4311@36.5912@.png"), None).unwrap();
        assert_eq!(
            q.position,
            Position::LonLat {
                lon: Degrees(120.4311),
                lat: Degrees(36.5912)
            }
        );
        assert_eq!((q.height, q.yaw), (None, Some(Degrees(90.0))));
        let t = parse_aerialvl(Path::new("@1678961041.25@120.4311@36.5912@.png"), Some(300.0)).unwrap();
        assert_eq!((t.position, t.height), (q.position, Some(Metres(300.0))));
        let e = parse_aerialvl(Path::new("@120.4@north@.png"), None).unwrap_err();
        assert!(e.to_string().contains("field 2 (latitude): \"north\""), "{e}");
        assert!(parse_aerialvl(Path::new("q0001.png"), None).is_err());
    }
}
