//! Photo headings. One convention everywhere: degrees clockwise from north to the photo's top edge, as
//! `hevpr synth-queries` records it, DJI's `GimbalYawDegree` says it and UAV-VisLoc's yaw column holds
//! it. A lookup's heading comes from one place, in this order: given explicitly (a flag, a query-set
//! column, a request parameter), the photo's metadata (`photo`), or none; with none, a rotation search
//! estimates it.

use crate::units::Degrees;
use serde::Serialize;

/// Where a lookup's heading came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum HeadingSource {
    /// Given with the lookup (`--yaw-deg`, `?yaw_deg=`).
    Explicit,
    /// The photo's XMP packet (the gimbal's or camera's yaw, else the airframe's).
    Xmp,
    /// The photo's EXIF GPSImgDirection.
    Exif,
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
            HeadingSource::Exif => "exif",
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn user_headings_are_checked() {
        assert_eq!(check(-360.0), Ok(Degrees(-360.0)));
        assert!(check(f64::NAN).is_err() && check(f64::INFINITY).is_err() && check(361.0).is_err());
    }
}
