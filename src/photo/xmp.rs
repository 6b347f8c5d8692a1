//! The XMP fields hevpr uses. The packet is the one the `image` crate's decoder extracts; roxmltree
//! parses it and properties are looked up by namespace URI, so any prefix a writer chose works, in
//! either of XMP's forms: an attribute of `rdf:Description` (as DJI writes) or an element (as exiftool
//! writes). A property inside a structure is named `Structure/Property`.
//!
//! Makers whose angle fields are documented: DJI (`drone-dji:Gimbal{Yaw,Pitch,Roll}Degree`,
//! `Flight{Yaw,Pitch,Roll}Degree`; NED, rotation order ZYX, pitch -90 straight down), Parrot Anafi
//! (`drone-parrot:Camera{Yaw,Pitch,Roll}Degree`, `Flight...Degree`, DJI's convention), Skydio
//! (`drone-skydio:CameraOrientationNED` with `Yaw`, `Pitch`, `Roll`, DJI's convention) and Pix4D's
//! camera namespace (`Camera:Yaw`, `Pitch`, `Roll`, pitch 0 straight down), which Parrot Sequoia,
//! MicaSense and Sentera write. No public description of Autel's own XMP fields was found; an Autel
//! photo carrying Pix4D's fields is read through those.

use super::{check_angle, check_position, check_positive, Angles, Convention, Dewarp, GpsFix, PhotoMeta, Sourced};
use crate::units::{Degrees, Metres};
use std::collections::HashMap;

const RDF: &str = "http://www.w3.org/1999/02/22-rdf-syntax-ns#";
const META: &str = "adobe:ns:meta/";
const DJI: &str = "http://www.dji.com/drone-dji/1.0/";
const PARROT: &str = "http://www.parrot.com/drone-parrot/1.0/";
const PIX4D: &str = "http://pix4d.com/camera/1.0/";
const SKYDIO: &str = "https://www.skydio.com/drone-skydio/1.0/";
const SKYDIO_HTTP: &str = "http://www.skydio.com/drone-skydio/1.0/";

/// Reads `bytes`' XMP packet into `m`.
pub(super) fn read(bytes: &[u8], m: &mut PhotoMeta) {
    let packet = match packet(bytes) {
        Ok(Some(p)) => p,
        Ok(None) => return,
        Err(e) => {
            m.problems.push(format!("XMP: unreadable: {e}"));
            return;
        }
    };
    let text = String::from_utf8_lossy(&packet);
    let text = text.trim_matches(|c: char| c == '\0' || c.is_whitespace() || c == '\u{feff}');
    match roxmltree::Document::parse(text) {
        Ok(doc) => fields(&Props::of(&doc), m),
        Err(e) => m.problems.push(format!("XMP: not well-formed XML: {e}")),
    }
}

/// The XMP packet of JPEG, PNG or TIFF bytes, as the `image` crate extracts it.
fn packet(bytes: &[u8]) -> Result<Option<Vec<u8>>, String> {
    use image::ImageDecoder;
    let reader = image::ImageReader::new(std::io::Cursor::new(bytes))
        .with_guessed_format()
        .map_err(|e| e.to_string())?;
    if reader.format().is_none() {
        return Ok(None);
    }
    let mut decoder = reader.into_decoder().map_err(|e| e.to_string())?;
    decoder.xmp_metadata().map_err(|e| e.to_string())
}

/// Every property value of a packet, by (namespace URI, name).
struct Props(HashMap<(String, String), String>);

impl Props {
    fn of(doc: &roxmltree::Document) -> Props {
        let is_property = |n: &roxmltree::Node| n.tag_name().namespace().is_some_and(|ns| ns != RDF && ns != META);
        let key = |within: Option<roxmltree::Node>, name: &str| match within {
            Some(s) => format!("{}/{name}", s.tag_name().name()),
            None => name.to_string(),
        };
        let mut map = HashMap::new();
        for node in doc.descendants().filter(|n| n.is_element()) {
            // The structure a property belongs to: the nearest enclosing property element.
            let parent = node.ancestors().skip(1).find(|a| a.is_element() && is_property(a));
            let holder = if is_property(&node) { Some(node) } else { parent };
            for a in node.attributes() {
                if let Some(ns) = a.namespace().filter(|&ns| ns != RDF) {
                    map.entry((ns.to_string(), key(holder, a.name())))
                        .or_insert_with(|| a.value().trim().to_string());
                }
            }
            if let Some(ns) = node.tag_name().namespace().filter(|_| is_property(&node)) {
                let text: String = node.children().filter_map(|c| c.text()).collect();
                if node.children().all(|c| c.is_text()) && !text.trim().is_empty() {
                    map.entry((ns.to_string(), key(parent, node.tag_name().name())))
                        .or_insert_with(|| text.trim().to_string());
                }
            }
        }
        Props(map)
    }

    fn get(&self, ns: &str, name: &str) -> Option<&str> {
        self.0.get(&(ns.to_string(), name.to_string())).map(String::as_str)
    }

    /// A number, or a problem naming `prefix:name` when the value is not one.
    fn num(&self, ns: &str, prefix: &str, name: &str, p: &mut Vec<String>) -> Option<f64> {
        let v = self.get(ns, name)?;
        match v.parse::<f64>() {
            Ok(x) => Some(x),
            Err(_) => {
                p.push(format!("XMP {prefix}:{name}: {v:?} is not a number"));
                None
            }
        }
    }

    /// Yaw, pitch and roll from three fields named `pattern` with `{}` for Yaw, Pitch and Roll.
    fn angles(
        &self,
        (ns, prefix): (&str, &str),
        pattern: &str,
        convention: Convention,
        p: &mut Vec<String>,
    ) -> Option<Angles> {
        let mut get = |part: &str, max: f64| {
            let name = pattern.replace("{}", part);
            let v = self.num(ns, prefix, &name, p)?;
            check_angle(v, &format!("XMP {prefix}:{name}"), max, p)
        };
        let (yaw_deg, pitch_deg, roll_deg) = (get("Yaw", 360.0), get("Pitch", 180.0), get("Roll", 180.0));
        (yaw_deg.is_some() || pitch_deg.is_some() || roll_deg.is_some()).then(|| Angles {
            yaw_deg,
            pitch_deg,
            roll_deg,
            convention,
            source: format!("XMP {prefix}:{}", pattern.replace("{}", "{Yaw,Pitch,Roll}")),
        })
    }
}

fn fields(x: &Props, m: &mut PhotoMeta) {
    let p = &mut m.problems;
    let dji = (DJI, "drone-dji");
    let parrot = (PARROT, "drone-parrot");
    let skydio_ns = if x.0.keys().any(|(ns, _)| ns == SKYDIO_HTTP) {
        SKYDIO_HTTP
    } else {
        SKYDIO
    };
    let skydio = (skydio_ns, "drone-skydio");
    let forward = Convention::CameraAxisForward;
    m.camera = x
        .angles(dji, "Gimbal{}Degree", forward, p)
        .or_else(|| x.angles(parrot, "Camera{}Degree", forward, p))
        .or_else(|| x.angles(skydio, "CameraOrientationNED/{}", forward, p))
        .or_else(|| x.angles((PIX4D, "Camera"), "{}", Convention::NadirBody, p));
    m.flight = x
        .angles(dji, "Flight{}Degree", forward, p)
        .or_else(|| x.angles(parrot, "Flight{}Degree", forward, p));
    let altitude = |name: &str, p: &mut Vec<String>| {
        let v = x.num(DJI, "drone-dji", name, p)?;
        if v.is_finite() && v.abs() < 20_000.0 {
            Some(Sourced::new(Metres(v), format!("XMP drone-dji:{name}")))
        } else {
            p.push(format!("XMP drone-dji:{name}: {v} m is not an altitude"));
            None
        }
    };
    m.relative_altitude = altitude("RelativeAltitude", p);
    m.absolute_altitude = altitude("AbsoluteAltitude", p);
    m.calibrated_focal_px = x
        .num(DJI, "drone-dji", "CalibratedFocalLength", p)
        .and_then(|f| check_positive(f, "XMP drone-dji:CalibratedFocalLength", "px", p));
    m.optical_centre_px = match (
        x.num(DJI, "drone-dji", "CalibratedOpticalCenterX", p),
        x.num(DJI, "drone-dji", "CalibratedOpticalCenterY", p),
    ) {
        (Some(cx), Some(cy)) if cx > 0.0 && cy > 0.0 => Some((cx, cy)),
        (Some(cx), Some(cy)) => {
            p.push(format!(
                "XMP drone-dji:CalibratedOpticalCenterX/Y: ({cx}, {cy}) px is not inside an image"
            ));
            None
        }
        _ => None,
    };
    m.dewarp = x.get(DJI, "DewarpData").and_then(|d| dewarp(d, p));
    if m.gps.is_none() {
        let lon = x
            .num(DJI, "drone-dji", "GpsLongitude", p)
            .or_else(|| x.num(DJI, "drone-dji", "GpsLongtitude", p));
        if let (Some(lat), Some(lon)) = (x.num(DJI, "drone-dji", "GpsLatitude", p), lon) {
            if check_position(lat, lon, "XMP drone-dji:GpsLatitude/GpsLongitude", p) {
                m.gps = Some(Sourced::new(
                    GpsFix {
                        lat: Degrees(lat),
                        lon: Degrees(lon),
                        alt_m: m.absolute_altitude.as_ref().map(|a| a.value.0),
                    },
                    "XMP drone-dji:GpsLatitude/GpsLongitude",
                ));
            }
        }
    }
}

/// DJI's `DewarpData`, `DATE;fx,fy,cx,cy,k1,k2,p1,p2,k3`.
fn dewarp(d: &str, p: &mut Vec<String>) -> Option<Dewarp> {
    let values = d.rsplit(';').next().unwrap_or(d);
    let v: Vec<f64> = values.split(',').filter_map(|s| s.trim().parse().ok()).collect();
    match v[..] {
        [fx, fy, cx, cy, ..] if fx > 0.0 && fy > 0.0 && fx.is_finite() && fy.is_finite() => {
            Some(Dewarp { fx, fy, cx, cy })
        }
        _ => {
            p.push(format!(
                "XMP drone-dji:DewarpData: {d:?} is not DATE;fx,fy,cx,cy,... with positive focal lengths"
            ));
            None
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A small JPEG with `packet` in an XMP APP1 segment.
    fn jpeg(packet: &str) -> Vec<u8> {
        use crate::photo::write::{app1, XMP_SIGNATURE};
        let img = image::RgbImage::from_pixel(16, 16, image::Rgb([90, 120, 60]));
        let mut j = Vec::new();
        image::codecs::jpeg::JpegEncoder::new(&mut j)
            .encode_image(&img)
            .unwrap();
        let mut out = j[..2].to_vec();
        out.extend(app1(XMP_SIGNATURE, packet.as_bytes()).unwrap());
        out.extend(&j[2..]);
        out
    }

    fn read(body: &str) -> PhotoMeta {
        let packet =
            format!("<x:xmpmeta xmlns:x=\"adobe:ns:meta/\"><rdf:RDF xmlns:rdf=\"{RDF}\">{body}</rdf:RDF></x:xmpmeta>");
        PhotoMeta::read(&jpeg(&packet), 16, 16)
    }

    #[test]
    fn dji_attributes_and_exiftool_elements_read_alike() {
        let attrs = read(&format!(
            "<rdf:Description xmlns:dji=\"{DJI}\" dji:GimbalYawDegree=\"-93.20\" dji:GimbalPitchDegree=\"-85.5\" \
             dji:GimbalRollDegree=\"+0.00\" dji:RelativeAltitude=\"+150.25\" dji:GpsLatitude=\"47.1\" \
             dji:GpsLongtitude=\"8.2\" dji:CalibratedFocalLength=\"3666.67\" \
             dji:DewarpData=\"2022-06-08;3713.29,3713.29,7.02,-8.72,-0.11,0.01,0,0,0\"/>"
        ));
        let elems = read(&format!(
            "<rdf:Description xmlns:drone-dji=\"{DJI}\"><drone-dji:GimbalYawDegree>-93.20</drone-dji:GimbalYawDegree>\
             <drone-dji:GimbalPitchDegree>-85.5</drone-dji:GimbalPitchDegree><drone-dji:GimbalRollDegree>0</drone-dji:GimbalRollDegree>\
             <drone-dji:RelativeAltitude>150.25</drone-dji:RelativeAltitude><drone-dji:GpsLatitude>47.1</drone-dji:GpsLatitude>\
             <drone-dji:GpsLongitude>8.2</drone-dji:GpsLongitude><drone-dji:CalibratedFocalLength>3666.67</drone-dji:CalibratedFocalLength>\
             <drone-dji:DewarpData>2022-06-08;3713.29,3713.29,7.02,-8.72,-0.11,0.01,0,0,0</drone-dji:DewarpData></rdf:Description>"
        ));
        for m in [&attrs, &elems] {
            assert!(m.problems.is_empty(), "{:?}", m.problems);
            let c = m.camera.as_ref().unwrap();
            assert_eq!(
                (c.yaw_deg, c.pitch_deg, c.roll_deg),
                (Some(-93.2), Some(-85.5), Some(0.0))
            );
            assert_eq!(m.relative_altitude.as_ref().unwrap().value, Metres(150.25));
            let gps = m.gps.as_ref().unwrap();
            assert_eq!((gps.value.lat, gps.value.lon), (Degrees(47.1), Degrees(8.2)));
            assert_eq!(m.calibrated_focal_px, Some(3666.67));
            assert_eq!(m.dewarp.unwrap().cx, 7.02);
            assert!((m.attitude().unwrap().value.tilt().0 - 4.5).abs() < 1e-9);
            assert!((m.heading().unwrap().value.0 + 93.2).abs() < 1e-9);
        }
    }

    #[test]
    fn other_makers_and_their_conventions() {
        let parrot = read(&format!(
            "<rdf:Description xmlns:drone-parrot=\"{PARROT}\" drone-parrot:CameraYawDegree=\"12\" \
             drone-parrot:CameraPitchDegree=\"-90\" drone-parrot:CameraRollDegree=\"0\"/>"
        ));
        let pix4d = read(&format!(
            "<rdf:Description xmlns:Camera=\"{PIX4D}\" Camera:Yaw=\"12\" Camera:Pitch=\"0\" Camera:Roll=\"0\"/>"
        ));
        let skydio = read(&format!(
            "<rdf:Description xmlns:drone-skydio=\"{SKYDIO}\"><drone-skydio:CameraOrientationNED rdf:parseType=\"Resource\">\
             <drone-skydio:Yaw>12</drone-skydio:Yaw><drone-skydio:Pitch>-90</drone-skydio:Pitch><drone-skydio:Roll>0</drone-skydio:Roll>\
             </drone-skydio:CameraOrientationNED></rdf:Description>"
        ));
        for m in [&parrot, &pix4d, &skydio] {
            assert!(m.problems.is_empty(), "{:?}", m.problems);
            let a = m.attitude().unwrap().value;
            assert!(
                a.tilt().0 < 1e-6 && (a.heading().0 - 12.0).abs() < 1e-9,
                "{:?}",
                m.camera
            );
        }
        assert!(skydio.camera.unwrap().source.contains("CameraOrientationNED"));
    }

    #[test]
    fn impossible_and_broken_values_are_problems_not_errors() {
        let m = read(&format!(
            "<rdf:Description xmlns:drone-dji=\"{DJI}\" drone-dji:GimbalYawDegree=\"720\" \
             drone-dji:FlightYawDegree=\"east\" drone-dji:GpsLatitude=\"95\" drone-dji:GpsLongitude=\"8\" \
             drone-dji:CalibratedFocalLength=\"0\"/>"
        ));
        assert!(m.heading().is_none() && m.gps.is_none() && m.calibrated_focal_px.is_none());
        let all = m.problems.join("\n");
        for want in [
            "GimbalYawDegree: 720",
            "FlightYawDegree: \"east\" is not a number",
            "latitude 95",
            "CalibratedFocalLength: 0",
        ] {
            assert!(all.contains(want), "{want}: {all}");
        }
        let broken = PhotoMeta::read(&jpeg("<x:xmpmeta xmlns:x=\"adobe:ns:meta/\"><rdf:RDF>"), 16, 16);
        assert!(
            broken.problems[0].starts_with("XMP: not well-formed"),
            "{:?}",
            broken.problems
        );
        let mut cut = jpeg("<x:xmpmeta/>");
        cut.truncate(40);
        let m = PhotoMeta::read(&cut, 16, 16);
        assert!(m.camera.is_none() && m.problems.iter().all(|p| p.starts_with("XMP") || p.starts_with("EXIF")));
    }
}
