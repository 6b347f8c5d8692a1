//! Why an answer is not refined, as its `reason` and `reason_kind` say.

use super::{MIN_INLIERS_SIMILARITY, MIN_MATCHES, MIN_PHOTO_FEATURES};
use serde::Serialize;

/// Why an answer is not refined.
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum Reason {
    /// Refinement was turned off (`--refine 0`, `?refine=0`).
    Off,
    /// The database keeps no map: built with `[refine] map = false`, or by an older hevpr.
    NoMap,
    /// The database's map could not be opened.
    MapUnreadable { message: String },
    /// The place stage returned no hits.
    NoHits,
    /// The photo has too little texture to match (water, a flat field, a blank frame).
    NoTexture { features: usize },
    /// No candidate had enough matches to fit.
    TooFewMatches { best: usize },
    /// No fit kept enough inliers.
    TooFewInliers { best: usize },
    /// Every fit with enough inliers was one no camera over flat ground makes.
    Degenerate { message: String },
}

impl Reason {
    /// The reason's JSON tag (`kind`).
    pub fn kind(&self) -> &'static str {
        match self {
            Reason::Off => "off",
            Reason::NoMap => "no_map",
            Reason::MapUnreadable { .. } => "map_unreadable",
            Reason::NoHits => "no_hits",
            Reason::NoTexture { .. } => "no_texture",
            Reason::TooFewMatches { .. } => "too_few_matches",
            Reason::TooFewInliers { .. } => "too_few_inliers",
            Reason::Degenerate { .. } => "degenerate",
        }
    }
}

impl std::fmt::Display for Reason {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Reason::Off => write!(f, "refinement is off"),
            Reason::NoMap => write!(
                f,
                "the database keeps no map (built with [refine] map = false or by an older hevpr): answered with the top tile; rebuild to refine"
            ),
            Reason::MapUnreadable { message } => write!(f, "the database's map cannot be read: {message}"),
            Reason::NoHits => write!(f, "the place stage found no tiles"),
            Reason::NoTexture { features } => {
                write!(f, "the photo has too little texture to match ({features} keypoints, {MIN_PHOTO_FEATURES} needed)")
            }
            Reason::TooFewMatches { best } => {
                write!(f, "too few matches with the map (best candidate {best}, {MIN_MATCHES} needed)")
            }
            Reason::TooFewInliers { best } => write!(
                f,
                "no consistent fit with the map (best candidate {best} inliers, {MIN_INLIERS_SIMILARITY} needed)"
            ),
            Reason::Degenerate { message } => write!(f, "degenerate fit: {message}"),
        }
    }
}
