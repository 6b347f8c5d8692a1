//! Photo headings. One convention everywhere: degrees clockwise from north to the photo's top edge, as
//! `hevpr synth-queries` records it, DJI's `GimbalYawDegree` says it and UAV-VisLoc's yaw column holds
//! it. A lookup's heading comes from one place, in this order: given explicitly (a flag, a query-set
//! column, a request parameter), the photo's XMP packet, or none; with none, a rotation search
//! estimates it.

use crate::units::Degrees;
use serde::Serialize;

/// Where a lookup's heading came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum HeadingSource {
    /// Given with the lookup (`--yaw-deg`, `?yaw_deg=`).
    Explicit,
    /// The photo's XMP packet (DJI `GimbalYawDegree`, else `FlightYawDegree`).
    Xmp,
    /// The query set's heading column.
    Csv,
    /// The best rotation of a rotation search.
    Estimated,
    /// Fitted by refining the answer against the map.
    Fitted,
    /// Nothing gave one and no rotation was searched: the photo was taken as north-up.
    None,
}

impl HeadingSource {
    /// The lowercase name used in JSON and metrics.
    pub fn name(self) -> &'static str {
        match self {
            HeadingSource::Explicit => "explicit",
            HeadingSource::Xmp => "xmp",
            HeadingSource::Csv => "csv",
            HeadingSource::Estimated => "estimated",
            HeadingSource::Fitted => "fitted",
            HeadingSource::None => "none",
        }
    }
}

/// The heading a lookup used.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Heading {
    /// Degrees clockwise from north to the photo's top edge; `None` with [`HeadingSource::None`].
    pub deg: Option<f64>,
    pub source: HeadingSource,
}

impl Heading {
    /// No heading: the photo is searched as it is.
    pub const NONE: Heading = Heading {
        deg: None,
        source: HeadingSource::None,
    };

    pub fn new(deg: Degrees, source: HeadingSource) -> Heading {
        Heading {
            deg: Some(deg.0),
            source,
        }
    }
}

/// Checks a heading given by a user: a finite number of degrees in [-360, 360].
pub fn check(deg: f64) -> Result<Degrees, String> {
    if deg.is_finite() && (-360.0..=360.0).contains(&deg) {
        Ok(Degrees(deg))
    } else {
        Err(format!(
            "{deg} is not a heading: give degrees clockwise from north in [-360, 360]"
        ))
    }
}

/// What a photo's XMP packet says of its heading.
#[derive(Debug, Clone, PartialEq)]
pub enum XmpHeading {
    Found(Degrees),
    /// No XMP packet, or one without a yaw.
    Absent,
    /// A packet whose yaw is unreadable: why. Not an error; the lookup goes on without it.
    Malformed(String),
}

/// The heading in the XMP packet of an image file's bytes (JPEG APP1, or any file that embeds the
/// packet as text): `drone-dji:GimbalYawDegree`, else `drone-dji:FlightYawDegree`, as an attribute
/// (`drone-dji:GimbalYawDegree="+12.30"`) or an element. XMP is plain text in the file, so a scan for
/// the packet and the two property names is all it takes.
pub fn from_xmp(bytes: &[u8]) -> XmpHeading {
    let Some(start) = find(bytes, b"<x:xmpmeta") else {
        return XmpHeading::Absent;
    };
    let end = find(&bytes[start..], b"</x:xmpmeta>").map_or(bytes.len(), |e| start + e);
    let packet = String::from_utf8_lossy(&bytes[start..end]);
    for key in ["drone-dji:GimbalYawDegree", "drone-dji:FlightYawDegree"] {
        if let Some(value) = property(&packet, key) {
            return match value.trim().trim_start_matches('+').parse::<f64>() {
                Ok(v) => match check(v) {
                    Ok(d) => XmpHeading::Found(d),
                    Err(e) => XmpHeading::Malformed(format!("XMP {key}: {e}")),
                },
                Err(_) => XmpHeading::Malformed(format!("XMP {key}: {value:?} is not a number")),
            };
        }
    }
    XmpHeading::Absent
}

fn find(haystack: &[u8], needle: &[u8]) -> Option<usize> {
    haystack.windows(needle.len()).position(|w| w == needle)
}

/// The value of `key` in an XMP packet, as an attribute or an element.
fn property<'a>(packet: &'a str, key: &str) -> Option<&'a str> {
    let mut from = 0;
    while let Some(i) = packet[from..].find(key) {
        let at = from + i + key.len();
        let rest = &packet[at..];
        if let Some(r) = rest.trim_start().strip_prefix('=') {
            let r = r.trim_start();
            let quote = r.chars().next()?;
            if quote == '"' || quote == '\'' {
                let body = &r[1..];
                return body.find(quote).map(|e| &body[..e]);
            }
        } else if let Some(body) = rest.strip_prefix('>') {
            return body.find('<').map(|e| &body[..e]);
        }
        from = at;
    }
    None
}

#[cfg(test)]
mod tests {
    use super::*;

    fn packet(body: &str) -> Vec<u8> {
        let mut b = b"\xff\xd8\xff\xe1junkhttp://ns.adobe.com/xap/1.0/\0".to_vec();
        b.extend(format!("<x:xmpmeta xmlns:x=\"adobe:ns:meta/\"><rdf:RDF><rdf:Description {body}</rdf:Description></rdf:RDF></x:xmpmeta>").as_bytes());
        b.extend(b"\xff\xd9");
        b
    }

    #[test]
    fn dji_attributes_and_elements() {
        let a = packet("drone-dji:FlightYawDegree=\"+10.5\" drone-dji:GimbalYawDegree=\"-93.20\">");
        assert_eq!(from_xmp(&a), XmpHeading::Found(Degrees(-93.2)));
        let e = packet("><drone-dji:FlightYawDegree>171.3</drone-dji:FlightYawDegree>");
        assert_eq!(from_xmp(&e), XmpHeading::Found(Degrees(171.3)));
        assert_eq!(from_xmp(b"\xff\xd8 no packet \xff\xd9"), XmpHeading::Absent);
        assert_eq!(from_xmp(&packet("tiff:Make=\"DJI\">")), XmpHeading::Absent);
    }

    #[test]
    fn broken_packets_are_not_errors() {
        let bad = packet("drone-dji:GimbalYawDegree=\"north-ish\">");
        assert!(matches!(from_xmp(&bad), XmpHeading::Malformed(m) if m.contains("not a number")));
        let far = packet("drone-dji:GimbalYawDegree=\"1e9\">");
        assert!(matches!(from_xmp(&far), XmpHeading::Malformed(_)));
        let cut = b"<x:xmpmeta drone-dji:GimbalYawDegree=\"12".to_vec();
        assert_eq!(from_xmp(&cut), XmpHeading::Absent);
    }

    #[test]
    fn user_headings_are_checked() {
        assert_eq!(check(-360.0), Ok(Degrees(-360.0)));
        assert!(check(f64::NAN).is_err() && check(f64::INFINITY).is_err() && check(361.0).is_err());
    }
}
