//! Metadata written into a JPEG the way a drone writes it: EXIF (kamadak-exif's writer) with the
//! image size, focal length, focal plane resolution, time and GPS, and a DJI-style XMP packet with the
//! gimbal's yaw, pitch and roll and the height above take-off. `hevpr synth-queries` writes its photos
//! with it, so a folder of simulated photos reads as a real flight's folder does.

use super::intrinsics::FILM_DIAGONAL_MM;
use super::{Attitude, Convention};
use crate::units::{Degrees, Metres};
use exif::experimental::Writer;
use exif::{Field, In, Rational, Tag, Value};

/// The width of the sensor simulated photos claim, millimetres (a 1-inch sensor): it sets the
/// FocalLength and FocalPlaneXResolution written, whose product is the focal length in pixels.
const SENSOR_WIDTH_MM: f64 = 13.2;

/// What a simulated photo records of itself.
#[derive(Debug, Clone, PartialEq)]
pub struct PhotoRecord {
    pub width_px: u32,
    pub height_px: u32,
    /// Focal length in pixels of the image as written.
    pub focal_px: f64,
    pub lat: Degrees,
    pub lon: Degrees,
    /// Height above the take-off point, which simulated flights take off from the ground they see.
    pub relative_altitude: Metres,
    /// `YYYY:MM:DD HH:MM:SS`.
    pub time: String,
    pub attitude: Attitude,
}

fn rational(v: f64, denom: u32) -> Rational {
    Rational {
        num: (v * denom as f64).round().max(0.0) as u32,
        denom,
    }
}

/// Degrees as degrees, minutes and seconds (to a millionth of a second).
fn dms(deg: f64) -> Value {
    let d = deg.abs();
    let (whole, minutes) = (d.floor(), (d.fract() * 60.0).floor());
    let seconds = (d * 3600.0 - whole * 3600.0 - minutes * 60.0).max(0.0);
    Value::Rational(vec![
        rational(whole, 1),
        rational(minutes, 1),
        rational(seconds, 1_000_000),
    ])
}

fn ascii(s: &str) -> Value {
    Value::Ascii(vec![s.as_bytes().to_vec()])
}

/// The EXIF block (a TIFF structure) of `r`.
fn exif_block(r: &PhotoRecord) -> Result<Vec<u8>, String> {
    let px_per_mm = r.width_px as f64 / SENSOR_WIDTH_MM;
    let f35 = r.focal_px * FILM_DIAGONAL_MM / (r.width_px as f64).hypot(r.height_px as f64);
    let f = |tag, value| Field {
        tag,
        ifd_num: In::PRIMARY,
        value,
    };
    let fields = [
        f(Tag::Make, ascii("hevpr")),
        f(Tag::Model, ascii("synth-queries")),
        f(Tag::PixelXDimension, Value::Long(vec![r.width_px])),
        f(Tag::PixelYDimension, Value::Long(vec![r.height_px])),
        f(
            Tag::FocalLength,
            Value::Rational(vec![rational(r.focal_px / px_per_mm, 10_000)]),
        ),
        f(
            Tag::FocalPlaneXResolution,
            Value::Rational(vec![rational(px_per_mm, 10_000)]),
        ),
        f(
            Tag::FocalPlaneYResolution,
            Value::Rational(vec![rational(px_per_mm, 10_000)]),
        ),
        f(Tag::FocalPlaneResolutionUnit, Value::Short(vec![4])),
        f(Tag::FocalLengthIn35mmFilm, Value::Short(vec![f35.round() as u16])),
        f(Tag::DateTimeOriginal, ascii(&r.time)),
        f(Tag::GPSVersionID, Value::Byte(vec![2, 3, 0, 0])),
        f(Tag::GPSLatitudeRef, ascii(if r.lat.0 < 0.0 { "S" } else { "N" })),
        f(Tag::GPSLatitude, dms(r.lat.0)),
        f(Tag::GPSLongitudeRef, ascii(if r.lon.0 < 0.0 { "W" } else { "E" })),
        f(Tag::GPSLongitude, dms(r.lon.0)),
    ];
    let mut w = Writer::new();
    for field in &fields {
        w.push_field(field);
    }
    let mut out = std::io::Cursor::new(Vec::new());
    w.write(&mut out, false).map_err(|e| format!("EXIF: {e}"))?;
    Ok(out.into_inner())
}

/// The DJI-style XMP packet of `r`.
fn xmp_packet(r: &PhotoRecord) -> String {
    let (yaw, pitch, roll) = r.attitude.to_angles(Convention::CameraAxisForward);
    let heading = r.attitude.heading();
    format!(
        "<?xpacket begin=\"\u{feff}\" id=\"W5M0MpCehiHzreSzNTczkc9d\"?>\
<x:xmpmeta xmlns:x=\"adobe:ns:meta/\"><rdf:RDF xmlns:rdf=\"http://www.w3.org/1999/02/22-rdf-syntax-ns#\">\
<rdf:Description rdf:about=\"\" xmlns:tiff=\"http://ns.adobe.com/tiff/1.0/\" \
xmlns:drone-dji=\"http://www.dji.com/drone-dji/1.0/\" tiff:Make=\"hevpr\" tiff:Model=\"synth-queries\" \
drone-dji:GpsLatitude=\"{:+.8}\" drone-dji:GpsLongitude=\"{:+.8}\" drone-dji:RelativeAltitude=\"{:+.2}\" \
drone-dji:GimbalYawDegree=\"{:+.6}\" drone-dji:GimbalPitchDegree=\"{:+.6}\" drone-dji:GimbalRollDegree=\"{:+.6}\" \
drone-dji:FlightYawDegree=\"{:+.6}\" drone-dji:FlightPitchDegree=\"+0.00\" drone-dji:FlightRollDegree=\"+0.00\"/>\
</rdf:RDF></x:xmpmeta><?xpacket end=\"w\"?>",
        r.lat.0, r.lon.0, r.relative_altitude.0, yaw.0, pitch.0, roll.0, heading.0
    )
}

/// What opens a JPEG's XMP segment.
pub(super) const XMP_SIGNATURE: &[u8] = b"http://ns.adobe.com/xap/1.0/\0";

/// One APP1 segment holding `payload` after its `signature`.
pub(super) fn app1(signature: &[u8], payload: &[u8]) -> Result<Vec<u8>, String> {
    let len = 2 + signature.len() + payload.len();
    if len > u16::MAX as usize {
        return Err(format!("APP1: {len} bytes is over a JPEG segment's 65,535"));
    }
    let mut seg = vec![0xff, 0xe1];
    seg.extend((len as u16).to_be_bytes());
    seg.extend(signature);
    seg.extend(payload);
    Ok(seg)
}

/// `jpeg` with `r`'s EXIF and XMP segments inserted after its start-of-image marker.
pub fn with_metadata(jpeg: &[u8], r: &PhotoRecord) -> Result<Vec<u8>, String> {
    if jpeg.len() < 2 || jpeg[..2] != [0xff, 0xd8] {
        return Err("not a JPEG: no start-of-image marker".into());
    }
    let exif = app1(b"Exif\0\0", &exif_block(r)?)?;
    let xmp = app1(XMP_SIGNATURE, xmp_packet(r).as_bytes())?;
    let mut out = Vec::with_capacity(jpeg.len() + exif.len() + xmp.len());
    out.extend(&jpeg[..2]);
    out.extend(exif);
    out.extend(xmp);
    out.extend(&jpeg[2..]);
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::photo::PhotoMeta;

    #[test]
    fn what_is_written_reads_back() {
        let img = image::RgbImage::from_fn(64, 48, |x, y| image::Rgb([(x * 4) as u8, (y * 5) as u8, 90]));
        let mut jpeg = Vec::new();
        image::codecs::jpeg::JpegEncoder::new_with_quality(&mut jpeg, 90)
            .encode_image(&img)
            .unwrap();
        let rec = PhotoRecord {
            width_px: 64,
            height_px: 48,
            focal_px: 45.7,
            lat: Degrees(-33.8765432),
            lon: Degrees(151.2345678),
            relative_altitude: Metres(237.5),
            time: "2026:12:25 10:11:12".into(),
            attitude: Attitude::from_frame(Degrees(-140.0), Degrees(7.0), Degrees(-4.0)),
        };
        let bytes = with_metadata(&jpeg, &rec).unwrap();
        let m = PhotoMeta::read(&bytes, 64, 48);
        assert!(m.problems.is_empty(), "{:?}", m.problems);
        assert_eq!(m.exif_size, Some((64, 48)));
        let gps = m.gps.as_ref().unwrap();
        assert!((gps.value.lat.0 + 33.8765432).abs() < 1e-8 && (gps.value.lon.0 - 151.2345678).abs() < 1e-8);
        assert!(gps.source.starts_with("EXIF"));
        assert_eq!(m.time.as_deref(), Some("2026-12-25T10:11:12"));
        assert_eq!(m.relative_altitude.as_ref().unwrap().value, Metres(237.5));
        let cam = crate::photo::PhotoCamera::of(
            &m,
            None,
            &crate::camera::Camera::new(
                crate::units::Pixels(640.0),
                crate::units::Pixels(480.0),
                crate::units::Pixels(500.0),
            ),
        );
        assert!((cam.focal_px - 45.7).abs() < 0.01 && cam.focal_source.contains("FocalPlaneXResolution"));
        let a = m.attitude().unwrap().value;
        assert!(a.0.abs_diff_eq(rec.attitude.0, 1e-3), "{a:?}");
        assert!((m.heading().unwrap().value.0 - rec.attitude.heading().0).abs() < 0.01);
        image::load_from_memory(&bytes).unwrap();
    }
}
