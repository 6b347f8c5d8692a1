//! The true position a locate request compares its answer with: the one the request gives (`truth_x`,
//! `truth_y` in the database's CRS, or `truth_lon`, `truth_lat`), else the photo's own GPS.

use super::error::ApiError;
use crate::database::Manifest;
use crate::localise::{Localisation, TruthView};
use crate::search::Answer;
use crate::units::Epsg;
use std::path::Path;

/// A true position given with a request.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Given {
    /// Metres in the database's CRS.
    Xy(f64, f64),
    /// WGS 84 degrees.
    LonLat(f64, f64),
}

impl Given {
    /// The position the four query parameters give, as pairs, or a 400 naming what is wrong.
    pub fn check(
        x: Option<f64>,
        y: Option<f64>,
        lon: Option<f64>,
        lat: Option<f64>,
    ) -> Result<Option<Given>, ApiError> {
        let bad = |what: &str| Err(ApiError::bad_request(format!("query string: {what}")));
        match (x, y, lon, lat) {
            (None, None, None, None) => Ok(None),
            (Some(x), Some(y), None, None) if x.is_finite() && y.is_finite() => Ok(Some(Given::Xy(x, y))),
            (Some(_), Some(_), None, None) => bad("truth_x, truth_y: not numbers of metres"),
            (None, None, Some(lon), Some(lat)) => {
                if !(-180.0..=180.0).contains(&lon) {
                    bad(&format!("truth_lon: {lon} is not between -180 and 180"))
                } else if !(-90.0..=90.0).contains(&lat) {
                    bad(&format!("truth_lat: {lat} is not between -90 and 90"))
                } else {
                    Ok(Some(Given::LonLat(lon, lat)))
                }
            }
            _ => bad(
                "give the true position as truth_x and truth_y (metres, the database's CRS) or as truth_lon and \
                 truth_lat (degrees), one pair",
            ),
        }
    }
}

/// The answer compared with the position `given`, else with the photo's GPS; `None` with neither.
pub fn compare(
    (m, db): (&Manifest, &Path),
    given: Option<Given>,
    answer: &Answer,
    l: &Localisation,
) -> Result<Option<TruthView>, ApiError> {
    let gps = answer.framing.as_ref().and_then(|f| f.gps.clone());
    let (epsg, to_db) = (Epsg(m.epsg), |pts: &[(f64, f64)]| {
        crate::imagery::transform_points(Epsg::WGS84, Epsg(m.epsg), pts, db).map_err(ApiError::internal)
    });
    let (xy, ll, source) = match (given, gps) {
        (Some(Given::Xy(x, y)), _) => {
            let ll = crate::imagery::transform_points(epsg, Epsg::WGS84, &[(x, y)], db).map_err(ApiError::internal)?;
            ((x, y), ll[0], "the request's truth_x, truth_y".to_string())
        }
        (Some(Given::LonLat(lon, lat)), _) => (
            to_db(&[(lon, lat)])?[0],
            (lon, lat),
            "the request's truth_lon, truth_lat".into(),
        ),
        (None, Some(g)) => {
            let ll = (g.value.lon.0, g.value.lat.0);
            (to_db(&[ll])?[0], ll, format!("the photo's GPS position, {}", g.source))
        }
        (None, None) => return Ok(None),
    };
    Ok(Some(TruthView::compare(m, (xy, ll), source, answer, l)))
}
