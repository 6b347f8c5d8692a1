//! Quantities with their units: metres, pixels, degrees and EPSG codes are distinct types so that a
//! footprint in metres can never be passed where a size in pixels is expected.

use serde::{Deserialize, Serialize};
use std::fmt;

/// A length on the ground or a coordinate in a metric CRS, in metres.
#[derive(Debug, Clone, Copy, PartialEq, PartialOrd, Default, Serialize, Deserialize)]
#[serde(transparent)]
pub struct Metres(pub f64);

impl Metres {
    /// The value in metres.
    pub fn get(self) -> f64 {
        self.0
    }
}

impl fmt::Display for Metres {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match f.precision() {
            Some(p) => write!(f, "{:.*} m", p, self.0),
            None => write!(f, "{} m", self.0),
        }
    }
}

/// A size or an offset in image pixels (possibly fractional, as for a footprint measured in source pixels).
#[derive(Debug, Clone, Copy, PartialEq, PartialOrd, Default, Serialize, Deserialize)]
#[serde(transparent)]
pub struct Pixels(pub f64);

impl Pixels {
    /// The value in pixels.
    pub fn get(self) -> f64 {
        self.0
    }
}

/// An angle in degrees (field of view, longitude, latitude).
#[derive(Debug, Clone, Copy, PartialEq, PartialOrd, Default, Serialize, Deserialize)]
#[serde(transparent)]
pub struct Degrees(pub f64);

impl Degrees {
    /// The angle in radians.
    pub fn to_radians(self) -> f64 {
        self.0.to_radians()
    }
}

/// An EPSG code naming a coordinate reference system.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(transparent)]
pub struct Epsg(pub u32);

impl Epsg {
    /// WGS 84 geographic coordinates (longitude, latitude in degrees).
    pub const WGS84: Epsg = Epsg(4326);

    /// The WGS 84 / UTM zone that contains a point.
    ///
    /// # Units
    /// `lon` and `lat` in degrees (WGS 84).
    pub fn utm_zone_of(lon: Degrees, lat: Degrees) -> Epsg {
        let zone = (((lon.0 + 180.0) / 6.0).floor() as i64).clamp(0, 59) as u32 + 1;
        if lat.0 >= 0.0 {
            Epsg(32600 + zone)
        } else {
            Epsg(32700 + zone)
        }
    }
}

impl fmt::Display for Epsg {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "EPSG:{}", self.0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn utm_zones() {
        assert_eq!(Epsg::utm_zone_of(Degrees(-72.3), Degrees(18.5)), Epsg(32618));
        assert_eq!(Epsg::utm_zone_of(Degrees(-115.2), Degrees(36.1)), Epsg(32611));
        assert_eq!(Epsg::utm_zone_of(Degrees(151.2), Degrees(-33.9)), Epsg(32756));
        assert_eq!(Epsg::utm_zone_of(Degrees(180.0), Degrees(1.0)), Epsg(32660));
        assert_eq!(Epsg::utm_zone_of(Degrees(-180.0), Degrees(1.0)), Epsg(32601));
    }

    #[test]
    fn display_carries_units() {
        assert_eq!(format!("{:.1}", Metres(12.345)), "12.3 m");
        assert_eq!(Epsg(32618).to_string(), "EPSG:32618");
    }
}
