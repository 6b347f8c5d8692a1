//! The EXIF fields hevpr uses, read with kamadak-exif from any container it knows (JPEG, TIFF, PNG,
//! WebP, HEIF). A damaged block gives what could be read, and its errors as problems.

use super::{check_angle, check_position, check_positive, GpsFix, PhotoMeta, Sourced};
use crate::units::Degrees;
use exif::{Exif, In, Reader, Tag, Value};

/// Reads `bytes`' EXIF into `m`.
pub(super) fn read(bytes: &[u8], m: &mut PhotoMeta) {
    let exif = match Reader::new()
        .continue_on_error(true)
        .read_from_container(&mut std::io::Cursor::new(bytes))
    {
        Ok(e) => e,
        Err(exif::Error::NotFound(_)) => return,
        Err(exif::Error::PartialResult(p)) => {
            let (e, errors) = p.into_inner();
            for err in errors {
                m.problems.push(format!("EXIF: damaged, read in part: {err}"));
            }
            e
        }
        Err(e) => {
            m.problems.push(format!("EXIF: unreadable: {e}"));
            return;
        }
    };
    fields(&exif, m);
}

fn field(e: &Exif, tag: Tag) -> Option<&Value> {
    e.get_field(tag, In::PRIMARY).map(|f| &f.value)
}

/// The `i`-th number of a field of any numeric type.
fn number(v: &Value, i: usize) -> Option<f64> {
    match v {
        Value::Rational(r) => r.get(i).map(|r| r.to_f64()),
        Value::SRational(r) => r.get(i).map(|r| r.to_f64()),
        Value::Float(f) => f.get(i).map(|&f| f as f64),
        Value::Double(f) => f.get(i).copied(),
        _ => v.get_uint(i).map(|u| u as f64),
    }
}

fn num(e: &Exif, tag: Tag) -> Option<f64> {
    field(e, tag).and_then(|v| number(v, 0))
}

fn text(e: &Exif, tag: Tag) -> Option<String> {
    match field(e, tag)? {
        Value::Ascii(parts) => parts
            .first()
            .map(|p| String::from_utf8_lossy(p).trim().trim_end_matches('\0').to_string())
            .filter(|s| !s.is_empty()),
        _ => None,
    }
}

fn fields(e: &Exif, m: &mut PhotoMeta) {
    let size = |x: Tag, y: Tag| Some((num(e, x)? as u32, num(e, y)? as u32));
    m.exif_size = size(Tag::PixelXDimension, Tag::PixelYDimension)
        .or_else(|| size(Tag::ImageWidth, Tag::ImageLength))
        .filter(|&(w, h)| w > 0 && h > 0);
    m.make = text(e, Tag::Make);
    m.model = text(e, Tag::Model);
    let p = &mut m.problems;
    m.focal_mm = num(e, Tag::FocalLength).and_then(|f| check_positive(f, "EXIF FocalLength", "mm", p));
    m.focal_35mm =
        num(e, Tag::FocalLengthIn35mmFilm).and_then(|f| check_positive(f, "EXIF FocalLengthIn35mmFilm", "mm", p));
    m.focal_plane_px_per_mm = focal_plane(e, p);
    m.time = text(e, Tag::DateTimeOriginal).and_then(|t| iso_time(&t, p));
    m.gps = gps(e, p);
    m.image_direction_deg = num(e, Tag::GPSImgDirection)
        .and_then(|d| check_angle(d, "EXIF GPSImgDirection", 360.0, p))
        .map(|d| Sourced::new(d, "EXIF GPSImgDirection"));
}

/// FocalPlaneX/YResolution in pixels per millimetre: ResolutionUnit 2 inch (the default), 3 cm, 4 mm,
/// 5 micrometre.
fn focal_plane(e: &Exif, p: &mut Vec<String>) -> Option<(f64, f64)> {
    let x = num(e, Tag::FocalPlaneXResolution)?;
    let y = num(e, Tag::FocalPlaneYResolution).unwrap_or(x);
    let unit = num(e, Tag::FocalPlaneResolutionUnit).unwrap_or(2.0) as u32;
    let mm = match unit {
        2 => 25.4,
        3 => 10.0,
        4 => 1.0,
        5 => 1e-3,
        u => {
            p.push(format!(
                "EXIF FocalPlaneResolutionUnit: {u} is not a unit (2 inch, 3 cm, 4 mm, 5 um)"
            ));
            return None;
        }
    };
    let x = check_positive(x, "EXIF FocalPlaneXResolution", "pixels per unit", p)?;
    let y = check_positive(y, "EXIF FocalPlaneYResolution", "pixels per unit", p)?;
    Some((x / mm, y / mm))
}

/// `YYYY:MM:DD HH:MM:SS` as `YYYY-MM-DDTHH:MM:SS`.
fn iso_time(t: &str, p: &mut Vec<String>) -> Option<String> {
    let b = t.as_bytes();
    let digits = |r: std::ops::Range<usize>| b.get(r).is_some_and(|s| s.iter().all(u8::is_ascii_digit));
    if b.len() >= 19
        && digits(0..4)
        && digits(5..7)
        && digits(8..10)
        && digits(11..13)
        && digits(14..16)
        && digits(17..19)
    {
        Some(format!("{}-{}-{}T{}", &t[0..4], &t[5..7], &t[8..10], &t[11..19]))
    } else {
        p.push(format!("EXIF DateTimeOriginal: {t:?} is not YYYY:MM:DD HH:MM:SS"));
        None
    }
}

/// Degrees, minutes and seconds with their hemisphere (`N`/`S`, `E`/`W`), as signed degrees.
fn dms(e: &Exif, tag: Tag, hemisphere: Tag, negative: u8) -> Option<f64> {
    let v = field(e, tag)?;
    let (d, mi, s) = (number(v, 0)?, number(v, 1).unwrap_or(0.0), number(v, 2).unwrap_or(0.0));
    let deg = d + mi / 60.0 + s / 3600.0;
    let neg = match field(e, hemisphere) {
        Some(Value::Ascii(p)) => p
            .first()
            .and_then(|s| s.first())
            .is_some_and(|&c| c.eq_ignore_ascii_case(&negative)),
        _ => false,
    };
    Some(if neg { -deg } else { deg })
}

fn gps(e: &Exif, p: &mut Vec<String>) -> Option<Sourced<GpsFix>> {
    let lat = dms(e, Tag::GPSLatitude, Tag::GPSLatitudeRef, b'S')?;
    let lon = dms(e, Tag::GPSLongitude, Tag::GPSLongitudeRef, b'W')?;
    if !check_position(lat, lon, "EXIF GPSLatitude/GPSLongitude", p) {
        return None;
    }
    let below = field(e, Tag::GPSAltitudeRef).and_then(|v| v.get_uint(0)) == Some(1);
    let alt_m = num(e, Tag::GPSAltitude).map(|a| if below { -a } else { a });
    Some(Sourced::new(
        GpsFix {
            lat: Degrees(lat),
            lon: Degrees(lon),
            alt_m,
        },
        "EXIF GPSLatitude/GPSLongitude",
    ))
}
