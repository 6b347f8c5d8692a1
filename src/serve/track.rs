//! Tracks over HTTP: `POST /v1/track/{id}/frames` (also `/track/{id}/frames`) appends a frame to the flight
//! `id` and answers with the fused state, the frame looked up as `/v1/locate` looks a photo up (the same
//! query parameters, and `time_s`: seconds from the flight's first frame, else the photo's EXIF time, else
//! one second after the frame before) and fused by the flight's own `track::Tracker`; `GET
//! /v1/track/{id}` gives every frame so far, `DELETE` ends the flight.

use super::error::ApiError;
use super::{look_up, Checked, LocateParams, Looked, Shared};
use crate::search::LookupOptions;
use crate::track::{exif_seconds, LookedUp, TrackFrame, TrackOptions, Tracker};
use axum::body::Bytes;
use axum::extract::{Path as UrlPath, Query, State};
use axum::http::StatusCode;
use axum::Json;
use std::collections::HashMap;
use std::sync::{Arc, Mutex};
use std::time::Instant;

/// Flights followed at once at most.
pub const MAX_TRACKS: usize = 64;
/// Frames a flight may hold.
pub const MAX_FRAMES: usize = 100_000;

/// One flight being followed.
pub struct Flight {
    tracker: Tracker,
    frames: Vec<TrackFrame>,
    /// The first frame's EXIF time (seconds since 1970), when it had one.
    first_exif_s: Option<f64>,
}

/// The flights a server follows, by id.
#[derive(Default)]
pub struct Tracks(Mutex<HashMap<String, Arc<Mutex<Flight>>>>);

fn check_id(id: &str) -> Result<(), ApiError> {
    let ok = !id.is_empty() && id.len() <= 64 && id.chars().all(|c| c.is_ascii_alphanumeric() || "-_.".contains(c));
    if ok {
        Ok(())
    } else {
        Err(ApiError::bad_request(format!(
            "track id {id:?}: use 1 to 64 letters, digits, '-', '_' or '.'"
        )))
    }
}

/// The frame's fields with its position in WGS 84 (`lonlat`) and the frame's index.
fn view(frame: &TrackFrame, index: usize, epsg: u32, lonlat: (f64, f64)) -> serde_json::Value {
    let mut v = serde_json::to_value(frame).unwrap_or_default();
    let finite = |d: f64| {
        if d.is_finite() {
            d.into()
        } else {
            serde_json::Value::Null
        }
    };
    v["frame"] = index.into();
    v["epsg"] = epsg.into();
    v["lon"] = finite(lonlat.0);
    v["lat"] = finite(lonlat.1);
    v
}

/// The WGS 84 positions of `frames`' estimates, from the database's CRS `epsg`.
fn lonlat(frames: &[TrackFrame], epsg: u32) -> Result<Vec<(f64, f64)>, ApiError> {
    crate::track::output::lonlat(frames, crate::units::Epsg(epsg), std::path::Path::new("track"))
        .map_err(ApiError::internal)
}

pub async fn add_frame(
    State(state): State<Shared>,
    UrlPath(id): UrlPath<String>,
    params: Result<Query<LocateParams>, axum::extract::rejection::QueryRejection>,
    body: Result<Bytes, axum::extract::rejection::BytesRejection>,
) -> Result<Json<serde_json::Value>, ApiError> {
    let t0 = Instant::now();
    check_id(&id)?;
    let Query(p) = params?;
    let body = body?;
    if body.is_empty() {
        return Err(ApiError::bad_request(
            "request body: empty; send the frame as a JPEG, PNG or TIFF image",
        ));
    }
    let time_s = p.time_s;
    if time_s.is_some_and(|t| !t.is_finite()) {
        return Err(ApiError::bad_request("query string: time_s: not a number of seconds"));
    }
    let name = p.image.clone();
    let current = state.snapshots.current();
    let Checked {
        opts,
        photo,
        focal_px,
        refine,
        ..
    } = p.check(
        state.limits.max_top,
        LookupOptions::for_database(&current.manifest),
        current.manifest.camera,
    )?;
    let flight = {
        let mut tracks = state.tracks.0.lock().expect("tracks lock");
        if !tracks.contains_key(&id) && tracks.len() >= MAX_TRACKS {
            return Err(ApiError::new(
                StatusCode::TOO_MANY_REQUESTS,
                format!("{MAX_TRACKS} flights are followed already: end one (DELETE /v1/track/ID) first"),
            ));
        }
        tracks
            .entry(id.clone())
            .or_insert_with(|| {
                Arc::new(Mutex::new(Flight {
                    tracker: Tracker::new(&current.manifest, &TrackOptions::default()),
                    frames: Vec::new(),
                    first_exif_s: None,
                }))
            })
            .clone()
    };
    let epsg = current.manifest.epsg;
    drop(current);
    let Looked {
        located,
        localisation,
        view: image,
        ..
    } = look_up(&state, (opts, photo, focal_px, refine), body, t0).await?;
    let frame_json = tokio::task::spawn_blocking(move || {
        let mut f = flight.lock().expect("flight lock");
        if f.frames.len() >= MAX_FRAMES {
            return Err(ApiError::new(
                StatusCode::PAYLOAD_TOO_LARGE,
                format!("track: holds {MAX_FRAMES} frames already; start another"),
            ));
        }
        let n = f.frames.len();
        let exif = located
            .answer
            .framing
            .as_ref()
            .and_then(|fr| fr.time.as_deref())
            .and_then(exif_seconds);
        if n == 0 {
            f.first_exif_s = exif;
        }
        let time = time_s
            .or_else(|| Some(exif? - f.first_exif_s?))
            .unwrap_or_else(|| f.frames.last().map_or(0.0, |l| l.time_s + 1.0));
        let image_name = std::path::PathBuf::from(name.unwrap_or_else(|| format!("frame-{n}")));
        let looked = LookedUp {
            view: &image,
            answer: &located.answer,
            localisation: &localisation,
        };
        let frame = f.tracker.push(&image_name, time, Ok(looked));
        let ll = lonlat(std::slice::from_ref(&frame), epsg)?[0];
        let v = view(&frame, n, epsg, ll);
        f.frames.push(frame);
        Ok(v)
    })
    .await
    .map_err(ApiError::internal)??;
    Ok(Json(frame_json))
}

pub async fn frames(
    State(state): State<Shared>,
    UrlPath(id): UrlPath<String>,
) -> Result<Json<serde_json::Value>, ApiError> {
    check_id(&id)?;
    let flight = state.tracks.0.lock().expect("tracks lock").get(&id).cloned();
    let flight = flight.ok_or_else(|| ApiError::new(StatusCode::NOT_FOUND, format!("track {id:?}: no such flight")))?;
    let epsg = state.snapshots.current().manifest.epsg;
    let f = flight.lock().expect("flight lock");
    let ll = lonlat(&f.frames, epsg)?;
    let frames: Vec<serde_json::Value> = f
        .frames
        .iter()
        .zip(ll)
        .enumerate()
        .map(|(i, (fr, ll))| view(fr, i, epsg, ll))
        .collect();
    Ok(Json(serde_json::json!({"track": id, "frames": frames})))
}

pub async fn end(State(state): State<Shared>, UrlPath(id): UrlPath<String>) -> Result<StatusCode, ApiError> {
    check_id(&id)?;
    match state.tracks.0.lock().expect("tracks lock").remove(&id) {
        Some(_) => Ok(StatusCode::NO_CONTENT),
        None => Err(ApiError::new(
            StatusCode::NOT_FOUND,
            format!("track {id:?}: no such flight"),
        )),
    }
}
