//! What an answer looks like outside: the serialisable views the command line, the HTTP API and eval print.

use super::*;

/// A hit's square footprint: its side and bbox (min x, min y, max x, max y) in `epsg`, metres.
#[derive(Debug, Clone, Serialize)]
pub struct FootprintView {
    pub epsg: u32,
    pub side_m: f64,
    pub bbox: [f64; 4],
}

/// One hit as answers show it: the tile, its level and height, its centre in the database's metric CRS
/// and in WGS 84, its footprint, its source and score.
#[derive(Debug, Clone, Serialize)]
pub struct HitView<'a> {
    pub tile_id: &'a str,
    pub level: u32,
    pub height_m: f64,
    pub x: f64,
    pub y: f64,
    pub lon: f64,
    pub lat: f64,
    pub footprint: FootprintView,
    pub source: &'a str,
    pub score: f32,
    /// Where the photo was taken if this is its tile, when that is not the tile's centre (a tilted
    /// photo, whose view was centred on the ground ahead of the camera); metres in the same CRS.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub photo_x: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub photo_y: Option<f64>,
}

/// The heading an answer searched with, where it came from, and why one the photo carried was not used.
#[derive(Debug, Clone, Serialize)]
pub struct HeadingView<'a> {
    pub deg: Option<f64>,
    pub source: crate::heading::HeadingSource,
    pub note: Option<&'a str>,
}

/// Milliseconds per stage; a server adds the stages before the search (decode, queue) and its own total.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct TimesView {
    #[serde(skip_serializing_if = "Option::is_none")]
    pub decode: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub queue: Option<f64>,
    pub encode: f64,
    pub height: f64,
    pub place: f64,
    pub total: f64,
}

/// An answer as the command line's JSON and the HTTP API show it; front ends flatten their own fields in.
#[derive(Debug, Clone, Serialize)]
pub struct AnswerView<'a> {
    pub hits: Vec<HitView<'a>>,
    pub levels_searched: &'a [usize],
    /// The searched levels' centre heights.
    pub levels_searched_m: Vec<f64>,
    pub fallback: bool,
    /// The heading the photo was searched with; the answer's own `heading` is the localisation's.
    #[serde(rename = "searched_heading")]
    pub heading: HeadingView<'a>,
    pub bytes_searched: u64,
    pub bytes_loaded: u64,
    pub time_ms: TimesView,
    /// The height prior and the height stage's own pick, when the lookup had a prior.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub height_prior: Option<&'a PriorUse>,
    /// What was done to the photo before it was encoded: its camera, tilt, crop or warp, and notes.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub photo: Option<&'a crate::photo::Framing>,
}

impl Answer {
    /// Where the photo was taken if `hit` is its tile: the tile's centre, less the ground ahead of the
    /// camera that a tilted photo's view was centred on (at the tile's height), in the database's CRS.
    pub fn photo_position(&self, hit: &PlaceHit) -> (f64, f64) {
        let r = &hit.record;
        match self.framing.as_deref().map(|f| f.ground_ahead) {
            Some([east, north]) => (r.x - east * r.height_m, r.y - north * r.height_m),
            None => (r.x, r.y),
        }
    }

    /// The answer's view: per hit the tile, its level and height, its centre in the database's metric
    /// CRS (`manifest.epsg`) and in WGS 84, and its square footprint as a bbox in that CRS.
    pub fn view<'a>(&'a self, manifest: &Manifest) -> AnswerView<'a> {
        let hits = self
            .hits
            .iter()
            .map(|h| {
                let r = &h.record;
                let half = r.footprint_m / 2.0;
                let (px, py) = self.photo_position(h);
                let shifted = (px, py) != (r.x, r.y);
                HitView {
                    photo_x: shifted.then_some(px),
                    photo_y: shifted.then_some(py),
                    tile_id: &r.tile_id,
                    level: r.level,
                    height_m: r.height_m,
                    x: r.x,
                    y: r.y,
                    lon: r.lon,
                    lat: r.lat,
                    footprint: FootprintView {
                        epsg: manifest.epsg,
                        side_m: r.footprint_m,
                        bbox: [r.x - half, r.y - half, r.x + half, r.y + half],
                    },
                    source: &r.source,
                    score: h.score,
                }
            })
            .collect();
        AnswerView {
            hits,
            levels_searched: &self.levels_searched,
            levels_searched_m: self
                .levels_searched
                .iter()
                .map(|&l| manifest.levels[l].centre_m)
                .collect(),
            fallback: self.fallback,
            heading: HeadingView {
                deg: self.heading.deg,
                source: self.heading.source,
                note: self.heading_note.as_deref(),
            },
            bytes_searched: self.bytes_searched,
            bytes_loaded: self.bytes_loaded,
            height_prior: self.prior.as_ref(),
            photo: self.framing.as_deref(),
            time_ms: TimesView {
                decode: None,
                queue: None,
                encode: self.times.encode_ms,
                height: self.times.height_ms,
                place: self.times.place_ms,
                total: self.times.total_ms(),
            },
        }
    }
}
