//! A track's files: track.csv (a row a frame), track.geojson (the line, and a point a frame with its
//! fields), track.gpx (GPX 1.1, which flight tools open), each written aside and renamed into place, and
//! track.png (plot.rs).

use super::TrackFrame;
use crate::database::Manifest;
use crate::error::FileError;
use crate::imagery::MapRaster;
use crate::staging::write_atomic;
use crate::units::Epsg;
use std::path::Path;

/// The file names in a track's folder.
pub const TRACK_CSV: &str = "track.csv";
pub const TRACK_GEOJSON: &str = "track.geojson";
pub const TRACK_GPX: &str = "track.gpx";
pub const TRACK_PNG: &str = "track.png";

/// track.csv's columns: the issue's, then the frame's own answer and its problems.
pub const CSV_HEADER: &str = "image,time_s,x,y,epsg,lon,lat,heading_deg,height_m,error_radius_m,fix,\
absolute_x,absolute_y,absolute_refined,absolute_confidence,rejected,problems\n";

/// Each frame's estimate in WGS 84 (lon, lat), NaN where it has none.
pub fn lonlat(frames: &[TrackFrame], epsg: Epsg, path: &Path) -> Result<Vec<(f64, f64)>, FileError> {
    let placed: Vec<(f64, f64)> = frames
        .iter()
        .filter(|f| f.estimate.x.is_finite())
        .map(|f| (f.estimate.x, f.estimate.y))
        .collect();
    let mut ll = crate::imagery::transform_points(epsg, Epsg::WGS84, &placed, path)
        .map_err(|e| FileError::new(path, e.to_string()))?
        .into_iter();
    Ok(frames
        .iter()
        .map(|f| match f.estimate.x.is_finite() {
            true => ll.next().unwrap_or((f64::NAN, f64::NAN)),
            false => (f64::NAN, f64::NAN),
        })
        .collect())
}

fn num(v: f64, digits: usize) -> String {
    if v.is_finite() {
        format!("{v:.digits$}")
    } else {
        String::new()
    }
}

fn quoted(s: &str) -> String {
    if s.contains([',', '"', '\n']) {
        format!("\"{}\"", s.replace('"', "\"\""))
    } else {
        s.to_string()
    }
}

fn fix_name(f: &TrackFrame) -> &'static str {
    match f.estimate.fix {
        super::FixKind::Absolute => "absolute",
        super::FixKind::Fused => "fused",
        super::FixKind::Propagated => "propagated",
        super::FixKind::None => "none",
    }
}

/// track.csv's text.
pub fn csv(frames: &[TrackFrame], ll: &[(f64, f64)], epsg: Epsg) -> String {
    let mut out = String::from(CSV_HEADER);
    for (f, &(lon, lat)) in frames.iter().zip(ll) {
        let e = &f.estimate;
        let a = f.absolute.as_ref();
        let name = f
            .image
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default();
        out.push_str(&format!(
            "{},{:.3},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{}\n",
            quoted(&name),
            f.time_s,
            num(e.x, 2),
            num(e.y, 2),
            epsg.0,
            num(lon, 7),
            num(lat, 7),
            num(e.heading_deg, 2),
            num(e.height_m, 1),
            num(e.error_radius_m, 2),
            fix_name(f),
            a.map_or(String::new(), |a| num(a.x, 2)),
            a.map_or(String::new(), |a| num(a.y, 2)),
            a.map_or(String::new(), |a| a.refined.to_string()),
            a.map_or(String::new(), |a| num(a.confidence, 3)),
            e.rejected,
            quoted(&f.problems.join("; ")),
        ));
    }
    out
}

/// track.geojson: the line through the placed frames, and a point a frame with its fields.
pub fn geojson(frames: &[TrackFrame], ll: &[(f64, f64)]) -> serde_json::Value {
    let line: Vec<[f64; 2]> = ll.iter().filter(|p| p.0.is_finite()).map(|&(x, y)| [x, y]).collect();
    let mut features = vec![serde_json::json!({
        "type": "Feature", "geometry": {"type": "LineString", "coordinates": line},
        "properties": {"kind": "track", "frames": frames.len()},
    })];
    for (f, &(lon, lat)) in frames.iter().zip(ll) {
        if !lon.is_finite() {
            continue;
        }
        let e = &f.estimate;
        features.push(serde_json::json!({
            "type": "Feature", "geometry": {"type": "Point", "coordinates": [lon, lat]},
            "properties": {
                "kind": "frame", "image": f.image, "time_s": f.time_s, "x": e.x, "y": e.y,
                "heading_deg": e.heading_deg, "height_m": e.height_m, "error_radius_m": e.error_radius_m,
                "fix": fix_name(f), "rejected": e.rejected, "absolute": f.absolute, "problems": f.problems,
            },
        }));
    }
    serde_json::json!({"type": "FeatureCollection", "features": features})
}

/// An ISO 8601 UTC time `s` seconds after 1970.
fn iso_time(s: f64) -> String {
    let whole = s.floor() as i64;
    let (days, rem) = (whole.div_euclid(86_400), whole.rem_euclid(86_400));
    // The civil date of a day count (Howard Hinnant's algorithm).
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z - era * 146_097;
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = doy - (153 * mp + 2) / 5 + 1;
    let m = if mp < 10 { mp + 3 } else { mp - 9 };
    let y = yoe + era * 400 + i64::from(m <= 2);
    let ms = ((s - whole as f64) * 1000.0).round() as i64;
    format!(
        "{y:04}-{m:02}-{d:02}T{:02}:{:02}:{:02}.{ms:03}Z",
        rem / 3600,
        rem / 60 % 60,
        rem % 60
    )
}

/// track.gpx: one track segment of the placed frames, times from `start_s` (seconds since 1970), the
/// height above the ground as `ele`.
pub fn gpx(frames: &[TrackFrame], ll: &[(f64, f64)], start_s: f64) -> String {
    let mut out = String::from(
        "<?xml version=\"1.0\" encoding=\"UTF-8\"?>\n<gpx version=\"1.1\" creator=\"hevpr track\" \
         xmlns=\"http://www.topografix.com/GPX/1/1\">\n  <metadata><desc>hevpr track: ele is the height above \
         the ground, metres</desc></metadata>\n  <trk>\n    <name>hevpr track</name>\n    <trkseg>\n",
    );
    for (f, &(lon, lat)) in frames.iter().zip(ll) {
        if !lon.is_finite() {
            continue;
        }
        out.push_str(&format!(
            "      <trkpt lat=\"{lat:.7}\" lon=\"{lon:.7}\"><ele>{:.1}</ele><time>{}</time></trkpt>\n",
            f.estimate.height_m,
            iso_time(start_s + f.time_s)
        ));
    }
    out.push_str("    </trkseg>\n  </trk>\n</gpx>\n");
    out
}

/// Writes track.csv, .geojson and .gpx into `dir` (made when absent), and track.png over the map of the
/// database at `db` with `truth` (a position a frame, `None` where unknown); without a map, the note why
/// no picture was drawn.
pub fn write(
    dir: &Path,
    (db, manifest): (&Path, &Manifest),
    frames: &[TrackFrame],
    truth: &[Option<(f64, f64)>],
    start_s: f64,
) -> Result<Option<String>, FileError> {
    let epsg = Epsg(manifest.epsg);
    std::fs::create_dir_all(dir).map_err(|e| FileError::new(dir, e))?;
    let ll = lonlat(frames, epsg, dir)?;
    write_atomic(&dir.join(TRACK_CSV), csv(frames, &ll, epsg).as_bytes())?;
    let gj = serde_json::to_string_pretty(&geojson(frames, &ll)).map_err(|e| FileError::new(dir, e))?;
    write_atomic(&dir.join(TRACK_GEOJSON), gj.as_bytes())?;
    write_atomic(&dir.join(TRACK_GPX), gpx(frames, &ll, start_s).as_bytes())?;
    let Some(map) = &manifest.map else {
        return Ok(Some(format!("no {TRACK_PNG}: the database has no map to draw it over")));
    };
    let path = db.join(&map.path);
    let raster = MapRaster::open(&path).map_err(|e| FileError::new(&path, e.to_string()))?;
    super::plot::plot(&dir.join(TRACK_PNG), &raster, frames, truth)?;
    Ok(None)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn iso_times_are_civil_dates() {
        assert_eq!(iso_time(0.0), "1970-01-01T00:00:00.000Z");
        assert_eq!(iso_time(1_780_308_000.5), "2026-06-01T10:00:00.500Z");
    }
}
