//! How answers show a localisation: the position, heading and the refinement's figures, flattened into
//! the search's answer by the command line's JSON and the HTTP API.

use super::fit::Model;
use super::{Localisation, Reason, RefineTimes};
use serde::Serialize;

/// A position as answers show it.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct PositionView {
    pub x_m: f64,
    pub y_m: f64,
    pub epsg: u32,
    pub lon: f64,
    pub lat: f64,
}

/// A localisation as the command line's JSON and the HTTP API show it, flattened into the answer.
#[derive(Debug, Clone, Serialize)]
pub struct LocalisationView<'a> {
    pub position: PositionView,
    /// The answer's heading: fitted when refined.
    pub heading: HeadingOut,
    pub height_m: f64,
    pub confidence: f64,
    pub refined: bool,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub reason: Option<String>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub reason_kind: Option<&'a Reason>,
    pub tilt_deg: Option<f64>,
    pub model: Option<Model>,
    pub matches: usize,
    pub inliers: usize,
    pub rank: usize,
    /// The footprint's corners in `position.epsg`.
    pub footprint: &'a [[f64; 2]],
    pub refine_ms: RefineTimes,
}

/// An answer as front ends show it: the search's fields and the localisation's, flattened together.
#[derive(Debug, Clone, Serialize)]
pub struct LocatedView<'a> {
    #[serde(flatten)]
    pub answer: crate::search::AnswerView<'a>,
    #[serde(flatten)]
    pub localisation: LocalisationView<'a>,
}

/// A heading as an answer gives it.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct HeadingOut {
    pub deg: Option<f64>,
    pub source: &'static str,
}

impl Localisation {
    pub fn view(&self) -> LocalisationView<'_> {
        LocalisationView {
            position: PositionView {
                x_m: self.x_m,
                y_m: self.y_m,
                epsg: self.epsg,
                lon: self.lon,
                lat: self.lat,
            },
            heading: HeadingOut {
                deg: self.heading.deg,
                source: if self.refined {
                    "fitted"
                } else {
                    self.heading.source.name()
                },
            },
            height_m: self.height_m,
            confidence: self.confidence,
            refined: self.refined,
            reason: self.reason.as_ref().map(|r| r.to_string()),
            reason_kind: self.reason.as_ref(),
            tilt_deg: self.tilt_deg,
            model: self.model,
            matches: self.matches,
            inliers: self.inliers,
            rank: self.rank,
            footprint: &self.footprint,
            refine_ms: self.times,
        }
    }
}

/// Where a photo was really taken (its GPS, or what the user says), and how far an answer lies from it.
#[derive(Debug, Clone, Serialize)]
pub struct TruthView {
    /// The position in the database's CRS, metres.
    pub x: f64,
    pub y: f64,
    pub lon: f64,
    pub lat: f64,
    /// Where it came from: the metadata field, or the request.
    pub source: String,
    pub inside_area: bool,
    /// The answer's distance from it, metres; absent outside the area or when not placed.
    pub error_m: Option<f64>,
    /// Each hit's distance from it (where the photo was taken if the hit is its tile), metres.
    pub hit_errors_m: Vec<f64>,
    /// The comparison in words.
    pub said: String,
}

impl TruthView {
    /// Compares `answer` and its localisation `l` with the true position (`x`, `y` in the database's CRS;
    /// `lon`, `lat` in WGS 84) that `source` gave.
    pub fn compare(
        manifest: &crate::database::Manifest,
        ((x, y), (lon, lat)): ((f64, f64), (f64, f64)),
        source: String,
        answer: &crate::search::Answer,
        l: &Localisation,
    ) -> TruthView {
        let inside_area = manifest.area_contains(x, y);
        let error_m = (l.x_m - x).hypot(l.y_m - y);
        let said = if !inside_area {
            format!("the true position ({source}) lies outside the database's area: not compared")
        } else if error_m.is_finite() {
            format!("{error_m:.1} m from the true position ({source})")
        } else {
            format!("not placed; the true position is x {x:.1}, y {y:.1} ({source})")
        };
        let hit_errors_m = answer
            .hits
            .iter()
            .map(|h| {
                let (hx, hy) = answer.photo_position(h);
                (hx - x).hypot(hy - y)
            })
            .collect();
        TruthView {
            x,
            y,
            lon,
            lat,
            source,
            inside_area,
            error_m: (inside_area && error_m.is_finite()).then_some(error_m),
            hit_errors_m,
            said,
        }
    }
}
