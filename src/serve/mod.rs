//! `hevpr serve`: hevpr's HTTP lookup API (README's "Lookups") on axum and tokio. Requests share one model, on one encoder
//! thread that batches whatever queries are waiting, and one level cache; image decoding runs on the
//! blocking pool, a few at a time. Limits: the body size (a layer), the pixel count read from the image
//! header before any decoding, the encoder queue's length. A new snapshot is picked up by polling the
//! manifest; SIGTERM or Ctrl-C stops accepting and lets running requests finish.

mod error;
mod map;
mod metrics;
mod snapshot;
mod track;
mod truth;
mod ui;
mod worker;

pub use error::ApiError;
pub use snapshot::{Refresh, Snapshots};

use crate::encoder::preprocess::{self, DecodeError};
use crate::heading::{self, Heading, HeadingSource};
use crate::localise::LocatedView;
use crate::photo::{FocalGiven, FrameOptions, Photo, PhotoMeta, PhotoReading};
use crate::search::{
    Locator, LookupOptions, PhotoOptions, PreparedPhoto, QueryPhoto, DEFAULT_ROTATIONS, MAX_ROTATIONS,
};
use crate::units::Pixels;
use axum::body::Bytes;
use axum::extract::{DefaultBodyLimit, MatchedPath, Query, Request, State};
use axum::http::{header, StatusCode};
use axum::middleware::{self, Next};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use axum::{Json, Router};
use image::DynamicImage;
use metrics::Metrics;
use serde::{Deserialize, Serialize};
use std::net::SocketAddr;
use std::sync::mpsc::{sync_channel, SyncSender, TrySendError};
use std::sync::Arc;
use std::time::{Duration, Instant};
use tokio::sync::{oneshot, Semaphore};

/// Limits on what a request may ask.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Limits {
    /// Request body bytes.
    pub max_body_bytes: usize,
    /// Image width x height, read from the header before decoding.
    pub max_pixels: u64,
    /// The largest `top` and `heights_top`.
    pub max_top: usize,
}

impl Limits {
    /// 32 MiB bodies, 50 megapixel images, 1,000 hits.
    pub const DEFAULT: Limits = Limits {
        max_body_bytes: 32 << 20,
        max_pixels: 50_000_000,
        max_top: 1000,
    };
}

impl Default for Limits {
    fn default() -> Self {
        Limits::DEFAULT
    }
}

/// How the server runs.
#[derive(Debug, Clone)]
pub struct ServeOptions {
    pub limits: Limits,
    /// Queries encoded together at most.
    pub max_batch: usize,
    /// Queries waiting for the encoder at most; more get 503.
    pub queue: usize,
    /// How often the manifest is checked for a new snapshot.
    pub poll: Duration,
    /// The level cache's budget for snapshots opened later.
    pub memory_budget_bytes: u64,
}

impl ServeOptions {
    /// Batches of up to 8, 64 waiting, the manifest checked every second.
    pub const DEFAULT: ServeOptions = ServeOptions {
        limits: Limits::DEFAULT,
        max_batch: 8,
        queue: 64,
        poll: Duration::from_secs(1),
        memory_budget_bytes: crate::search::DEFAULT_BUDGET_BYTES,
    };
}

impl Default for ServeOptions {
    fn default() -> Self {
        ServeOptions::DEFAULT
    }
}

/// A server problem before it serves.
#[derive(Debug, thiserror::Error)]
pub enum ServeError {
    #[error("cannot listen on {addr}: {source}")]
    Bind { addr: SocketAddr, source: std::io::Error },
    #[error("{0}")]
    Io(#[from] std::io::Error),
}

/// What a server's routes share: the database snapshots, the encoder worker's queue, metrics, limits.
pub struct AppState {
    snapshots: Arc<Snapshots>,
    jobs: SyncSender<worker::Job>,
    metrics: Metrics,
    limits: Limits,
    decoders: Semaphore,
    image_size: u32,
    encoder: crate::encoder::weights::Identity,
    /// The arithmetic queries are encoded in (the database's may differ).
    precision: crate::encoder::Precision,
    /// Map tiles rendered, encoded, by snapshot.
    tiles: Arc<map::TileCache>,
    /// The flights followed frame by frame.
    tracks: track::Tracks,
}

type Shared = Arc<AppState>;

/// A server's state and the thread that owns the model: the routes ([`app`]) send it their photos.
pub struct Server {
    pub state: Arc<AppState>,
    /// The encoder thread; it ends when every sender of its queue (the state) is gone.
    pub worker: std::thread::JoinHandle<()>,
}

/// Builds the state and starts the encoder thread, for [`app`]; no socket is opened.
pub fn start(locator: Locator, opts: &ServeOptions) -> Result<Server, ServeError> {
    let (searcher, encoder) = locator.into_parts();
    let snapshots = Arc::new(Snapshots::new(
        searcher,
        opts.memory_budget_bytes,
        encoder.identity.weights_sha256.clone(),
    ));
    let (jobs, queue) = sync_channel(opts.queue);
    let state = Arc::new(AppState {
        snapshots: snapshots.clone(),
        jobs,
        metrics: Metrics::new(),
        limits: opts.limits,
        decoders: Semaphore::new(std::thread::available_parallelism().map_or(2, |n| n.get())),
        image_size: encoder.config.image_size as u32,
        encoder: encoder.identity.clone(),
        precision: encoder.precision,
        tiles: Arc::new(map::TileCache::new(map::TILE_CACHE_BYTES)),
        tracks: track::Tracks::default(),
    });
    let max_batch = opts.max_batch.max(1);
    let worker = std::thread::Builder::new()
        .name("hevpr-encoder".into())
        .spawn(move || worker::run(encoder, snapshots, queue, max_batch))?;
    Ok(Server { state, worker })
}

/// Serves a database with the encoder it was built with on `addr` until SIGTERM or Ctrl-C;
/// `on_listen` gets the bound address (port 0 picks a free one).
pub fn run(
    locator: Locator,
    addr: SocketAddr,
    opts: ServeOptions,
    on_listen: impl FnOnce(SocketAddr),
) -> Result<(), ServeError> {
    let rt = tokio::runtime::Builder::new_multi_thread().enable_all().build()?;
    let Server { state, worker } = start(locator, &opts)?;
    rt.block_on(async {
        let listener = tokio::net::TcpListener::bind(addr)
            .await
            .map_err(|source| ServeError::Bind { addr, source })?;
        on_listen(listener.local_addr()?);
        let watcher = tokio::spawn(watch(state.clone(), opts.poll));
        let served = axum::serve(listener, app(state))
            .with_graceful_shutdown(shutdown())
            .await;
        watcher.abort();
        served.map_err(ServeError::from)
    })?;
    // The router and its state (the queue's sender) are gone: the worker drains and exits.
    drop(rt);
    let _ = worker.join();
    Ok(())
}

/// The HTTP API's routes over `state`, with their limits as layers: serve it on a listener, or call it
/// directly (tests do, as a tower service).
pub fn app(state: Arc<AppState>) -> Router {
    let body_limit = state.limits.max_body_bytes;
    Router::new()
        .route("/v1/locate", post(locate))
        .route("/v1/info", get(info))
        .route("/v1/health", get(health))
        .route("/metrics", get(metrics_text))
        .route("/v1/track/{id}/frames", post(track::add_frame))
        .route("/track/{id}/frames", post(track::add_frame))
        .route("/v1/track/{id}", get(track::frames).delete(track::end))
        .route("/v1/map/info", get(map::info))
        .route("/v1/map/bounds", get(map::bounds))
        .route("/v1/map/coverage", get(map::coverage_json))
        .route("/v1/map/tiles/{tms}/{z}/{x}/{y}", get(map::tile))
        .route("/v1/map/{tms}/tilejson.json", get(map::tilejson))
        .route("/v1/map/tileMatrixSets/{tms}", get(map::tile_matrix_set))
        .route("/", get(ui::page))
        .route("/favicon.ico", get(ui::favicon))
        .route("/ui/", get(ui::page))
        .route("/ui/{*path}", get(ui::file))
        .fallback(|| async { ApiError::new(StatusCode::NOT_FOUND, "no such endpoint") })
        .layer(middleware::from_fn_with_state(state.clone(), count_requests))
        .layer(DefaultBodyLimit::max(body_limit))
        .layer(middleware::from_fn(ui::security_headers))
        .with_state(state)
}

async fn shutdown() {
    let ctrl_c = async {
        let _ = tokio::signal::ctrl_c().await;
    };
    #[cfg(unix)]
    let term = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut s) => {
                s.recv().await;
            }
            Err(_) => std::future::pending::<()>().await,
        }
    };
    #[cfg(not(unix))]
    let term = std::future::pending::<()>();
    tokio::select! {
        _ = ctrl_c => {},
        _ = term => {},
    }
    eprintln!("hevpr serve: shutting down; running requests finish");
}

async fn watch(state: Shared, every: Duration) {
    let mut tick = tokio::time::interval(every);
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    loop {
        tick.tick().await;
        let snapshots = state.snapshots.clone();
        match tokio::task::spawn_blocking(move || snapshots.refresh()).await {
            Ok(Refresh::Switched(n)) => {
                state.metrics.snapshot_switches.inc();
                eprintln!("hevpr serve: now serving snapshot {n}");
            }
            Ok(Refresh::Refused(why)) => {
                state.metrics.snapshot_refused.inc();
                eprintln!("hevpr serve: new snapshot not served: {why}");
            }
            Ok(Refresh::Unchanged) | Err(_) => {}
        }
    }
}

async fn count_requests(State(state): State<Shared>, req: Request, next: Next) -> Response {
    let endpoint = req
        .extensions()
        .get::<MatchedPath>()
        .map_or_else(|| "other".to_string(), |p| p.as_str().to_string());
    let res = next.run(req).await;
    state.metrics.count_request(&endpoint, res.status().as_u16());
    res
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct LocateParams {
    heights_top: Option<usize>,
    top: Option<usize>,
    full: Option<bool>,
    /// The photo's heading, degrees clockwise from north to its top edge.
    yaw_deg: Option<f64>,
    /// `unknown`: search rotations whatever the photo's metadata says of its heading; `known` (the default):
    /// the given `yaw_deg`, else the metadata's heading, else a search of rotations.
    heading: Option<String>,
    /// Rotations searched when the heading is unknown.
    rotations: Option<usize>,
    /// Candidates refined against the map (0: none).
    refine: Option<usize>,
    /// The photo's focal length in pixels of the file, before its metadata's.
    focal_px: Option<f64>,
    /// The photo's horizontal field of view in degrees, before its metadata's.
    hfov_deg: Option<f64>,
    /// Read no metadata: the photo is the recipe camera's, looking straight down.
    ignore_metadata: Option<bool>,
    /// The flight height above the ground, metres: the height stage picks among the levels near it.
    height_m: Option<f64>,
    /// Take the height from the photo's height above take-off (DJI RelativeAltitude).
    relative_altitude: Option<bool>,
    /// How far the take-off point lies above the ground the photo sees, metres.
    takeoff_ground_m: Option<f64>,
    /// Where the photo was taken, to compare the answer with: metres in the database's CRS...
    truth_x: Option<f64>,
    truth_y: Option<f64>,
    /// ...or degrees of WGS 84.
    truth_lon: Option<f64>,
    truth_lat: Option<f64>,
    /// A track frame's time: seconds from the flight's first frame.
    time_s: Option<f64>,
    /// A track frame's name.
    image: Option<String>,
}

/// A locate request's query string, checked.
struct Checked {
    opts: LookupOptions,
    photo: PhotoOptions,
    /// The focal length given in pixels of the file, scaled once the photo is shrunk.
    focal_px: Option<f64>,
    refine: usize,
    truth: Option<truth::Given>,
}

impl LocateParams {
    /// The lookup the query string asks for, over the database's `defaults` (a `heights_top` alone asks
    /// for a two-stage lookup), or a 400 naming the parameter out of range.
    fn check(
        &self,
        max_top: usize,
        defaults: LookupOptions,
        camera: crate::camera::Camera,
    ) -> Result<Checked, ApiError> {
        let opts = LookupOptions {
            heights_top: self.heights_top.unwrap_or(defaults.heights_top),
            top: self.top.unwrap_or(defaults.top),
            full: self.full.unwrap_or(defaults.full && self.heights_top.is_none()),
            use_prior: true,
        };
        for (name, v) in [("heights_top", opts.heights_top), ("top", opts.top)] {
            if v == 0 || v > max_top {
                return Err(ApiError::bad_request(format!(
                    "query string: {name}: {v} is not between 1 and {}",
                    max_top
                )));
            }
        }
        let explicit = match self.yaw_deg {
            Some(d) => Some(
                heading::check(d)
                    .map(|d| Heading::new(d, HeadingSource::Explicit))
                    .map_err(|e| ApiError::bad_request(format!("query string: yaw_deg: {e}")))?,
            ),
            None => None,
        };
        let rotations = self.rotations.unwrap_or(DEFAULT_ROTATIONS);
        if !(1..=MAX_ROTATIONS).contains(&rotations) {
            return Err(ApiError::bad_request(format!(
                "query string: rotations: {rotations} is not between 1 and {MAX_ROTATIONS}"
            )));
        }
        let refine = self.refine.unwrap_or(crate::localise::DEFAULT_CANDIDATES);
        if refine > crate::localise::MAX_CANDIDATES {
            return Err(ApiError::bad_request(format!(
                "query string: refine: {refine} is not between 0 and {}",
                crate::localise::MAX_CANDIDATES
            )));
        }
        let bad = |what: String| Err(ApiError::bad_request(format!("query string: {what}")));
        let field = |name: &'static str| move |e: String| ApiError::bad_request(format!("query string: {name}: {e}"));
        let focal = match (self.focal_px, self.hfov_deg) {
            (Some(_), Some(_)) => return bad("give focal_px or hfov_deg, not both".into()),
            // Checked here, given once the photo is shrunk (its pixels scaled).
            (Some(f), None) => FocalGiven::px(f).map(|_| None).map_err(field("focal_px"))?,
            (None, Some(a)) => Some(FocalGiven::hfov(a).map_err(field("hfov_deg"))?),
            (None, None) => None,
        };
        match (self.height_m, self.takeoff_ground_m) {
            (Some(h), _) if !(h.is_finite() && h > 0.0) => {
                return bad(format!("height_m: {h} is not a positive height"))
            }
            (_, Some(t)) if !t.is_finite() => return bad(format!("takeoff_ground_m: {t} is not a number of metres")),
            _ => {}
        }
        let reading = PhotoReading {
            focal,
            metadata: !self.ignore_metadata.unwrap_or(false),
            ..PhotoReading::default()
        };
        let mut photo = PhotoOptions::new(
            FrameOptions {
                recipe: camera,
                reading,
            },
            rotations,
        );
        photo.heading = explicit;
        photo.heading_unknown = match self.heading.as_deref() {
            None | Some("known") => false,
            Some("unknown") if explicit.is_none() => true,
            Some("unknown") => return bad("heading: unknown, yet yaw_deg gives it".into()),
            Some(other) => return bad(format!("heading: {other:?} is neither known nor unknown")),
        };
        photo.height_m = self.height_m;
        photo.relative_altitude = self.relative_altitude.unwrap_or(false);
        photo.takeoff_above_ground_m = self.takeoff_ground_m.unwrap_or(0.0);
        Ok(Checked {
            opts,
            photo,
            focal_px: self.focal_px,
            refine,
            truth: truth::Given::check(self.truth_x, self.truth_y, self.truth_lon, self.truth_lat)?,
        })
    }
}

async fn locate(
    State(state): State<Shared>,
    params: Result<Query<LocateParams>, axum::extract::rejection::QueryRejection>,
    body: Result<Bytes, axum::extract::rejection::BytesRejection>,
) -> Result<Response, ApiError> {
    let t0 = Instant::now();
    let Query(p) = params?;
    let body = body?;
    if p.time_s.is_some() || p.image.is_some() {
        return Err(ApiError::bad_request(
            "query string: time_s and image are a track frame's: post it to /v1/track/ID/frames",
        ));
    }
    let current = state.snapshots.current();
    let Checked {
        opts,
        photo: photo_opts,
        focal_px,
        refine,
        truth: given,
    } = p.check(
        state.limits.max_top,
        LookupOptions::for_database(&current.manifest),
        current.manifest.camera,
    )?;
    drop(current);
    if body.is_empty() {
        return Err(ApiError::bad_request(
            "request body: empty; send a JPEG, PNG or TIFF image",
        ));
    }

    let Looked {
        located,
        localisation,
        decode_s,
        ..
    } = look_up(&state, (opts, photo_opts, focal_px, refine), body, t0).await?;
    let a = &located.answer;
    let searcher = &located.snapshot.searcher;
    let manifest = &searcher.manifest;
    let truth = truth::compare((manifest, &searcher.db), given, a, &localisation)?;
    let mut answer = a.view(manifest);
    answer.time_ms.decode = Some(decode_s * 1e3);
    answer.time_ms.queue = Some(located.queue_ms);
    answer.time_ms.total = t0.elapsed().as_secs_f64() * 1e3;
    let body = LocateResponse {
        answer: LocatedView {
            answer,
            localisation: localisation.view(),
        },
        snapshot: manifest.snapshot,
        epsg: manifest.epsg,
        batch: located.batch,
        truth,
    };
    Ok(Json(body).into_response())
}

/// A photo looked up: the worker's answer (with the snapshot it came from), its refinement, the view
/// refinement matched, and the seconds decoding took.
struct Looked {
    located: worker::Located,
    localisation: crate::localise::Localisation,
    view: image::Rgb32FImage,
    decode_s: f64,
}

/// Decodes and frames `body` (a few at a time, on the blocking pool), has the encoder worker search it,
/// refines the answer, and records the stages' times; `t0` is when the request came.
async fn look_up(
    state: &Shared,
    (opts, photo_opts, focal_px, refine): (LookupOptions, PhotoOptions, Option<f64>, usize),
    body: Bytes,
    t0: Instant,
) -> Result<Looked, ApiError> {
    let permit = state.decoders.acquire().await.map_err(ApiError::internal)?;
    let (size, max_pixels) = (state.image_size, state.limits.max_pixels);
    let (prepared, photo) = tokio::task::spawn_blocking(move || {
        let img = decode(&body, max_pixels)?;
        prepare(&img, &body, photo_opts, focal_px, size)
    })
    .await
    .map_err(ApiError::internal)??;
    drop(permit);
    let decode_s = t0.elapsed().as_secs_f64();

    let (reply, answer) = oneshot::channel();
    let job = worker::Job {
        prepared,
        opts,
        queued: Instant::now(),
        reply,
    };
    state.jobs.try_send(job).map_err(|e| match e {
        TrySendError::Full(_) => ApiError::new(
            StatusCode::SERVICE_UNAVAILABLE,
            "busy: the encoder queue is full; retry later",
        ),
        TrySendError::Disconnected(_) => ApiError::new(StatusCode::SERVICE_UNAVAILABLE, "shutting down"),
    })?;
    let located = answer
        .await
        .map_err(|_| ApiError::internal("the encoder worker stopped"))??;
    let (located, localisation, view) = tokio::task::spawn_blocking(move || {
        let l = located.snapshot.refiner.localise(&photo, &located.answer, refine);
        (located, l, photo)
    })
    .await
    .map_err(ApiError::internal)?;

    let a = &located.answer;
    let m = &state.metrics;
    m.observe_stage("decode", decode_s);
    m.observe_stage("queue", located.queue_ms / 1e3);
    m.observe_stage("encode", a.times.encode_ms / 1e3);
    m.observe_stage("height", a.times.height_ms / 1e3);
    m.observe_stage("place", a.times.place_ms / 1e3);
    m.observe_stage("refine", localisation.times.total / 1e3);
    m.observe_stage("total", t0.elapsed().as_secs_f64());
    m.bytes_searched.inc_by(a.bytes_searched);
    m.bytes_loaded.inc_by(a.bytes_loaded);
    m.batch_size.observe(located.batch as f64);
    m.count_heading(a.heading.source);
    Ok(Looked {
        located,
        localisation,
        view,
        decode_s,
    })
}

/// A locate answer: the search answer with the server's own fields flattened in.
#[derive(Serialize)]
struct LocateResponse<'a> {
    #[serde(flatten)]
    answer: LocatedView<'a>,
    snapshot: u64,
    epsg: u32,
    batch: usize,
    /// The answer against the true position, when the request or the photo's GPS gives one.
    #[serde(skip_serializing_if = "Option::is_none")]
    truth: Option<crate::localise::TruthView>,
}

/// The encoder's square inputs of a decoded photo and the framed view refinement matches: the photo is
/// shrunk before it is widened to f32 (so a large one is never held as f32 whole), its metadata read
/// from the body, then framed, oriented and given its height prior as `opts` says.
fn prepare(
    img: &DynamicImage,
    body: &[u8],
    mut opts: PhotoOptions,
    focal_px: Option<f64>,
    size: u32,
) -> Result<(PreparedPhoto, image::Rgb32FImage), ApiError> {
    let image = preprocess::shrunk(img, size);
    let mut meta = PhotoMeta::read(body, image.width(), image.height());
    // The metadata's pixel values refer to the file as sent.
    meta.exif_size = meta.exif_size.or(Some((img.width(), img.height())));
    if let Some(f) = focal_px {
        opts.frame.reading.focal = Some(FocalGiven::Px(Pixels(f * image.width() as f64 / img.width() as f64)));
    }
    let q = QueryPhoto::from_photo(Photo { image, meta }, &opts)
        .map_err(|e| ApiError::new(StatusCode::UNPROCESSABLE_ENTITY, format!("image: {e}")))?;
    let prepared = q.prepare(size);
    Ok((prepared, q.refine.unwrap_or(q.image)))
}

/// Decodes an image body through the one photo decoder ([`preprocess::decode_image`]), its problems as
/// HTTP statuses.
fn decode(body: &[u8], max_pixels: u64) -> Result<DynamicImage, ApiError> {
    preprocess::decode_image(body, max_pixels).map_err(|e| {
        let status = match e {
            DecodeError::NotAnImage => StatusCode::UNSUPPORTED_MEDIA_TYPE,
            DecodeError::TooManyPixels { .. } => StatusCode::PAYLOAD_TOO_LARGE,
            DecodeError::Unreadable(_) | DecodeError::NoPixels { .. } => StatusCode::BAD_REQUEST,
        };
        let what = if status == StatusCode::UNSUPPORTED_MEDIA_TYPE {
            "request body"
        } else {
            "image"
        };
        ApiError::new(status, format!("{what}: {e}"))
    })
}

async fn info(State(state): State<Shared>) -> Json<serde_json::Value> {
    let s = state.snapshots.current();
    let m = &s.manifest;
    let c = s.cache_stats();
    Json(serde_json::json!({
        "db": s.db,
        "snapshot": m.snapshot,
        "area": m.area,
        "epsg": m.epsg,
        "camera": m.camera,
        "levels": m.levels,
        "encoder": m.encoder,
        "loaded_encoder": {
            "architecture": state.encoder.architecture, "weights_sha256": state.encoder.weights_sha256,
            "precision": state.precision,
        },
        "place_bytes": s.full_bytes(),
        "shards": m.shards.len(),
        "cache": {
            "budget_bytes": c.budget_bytes, "resident_bytes": c.resident_bytes, "levels": c.levels,
            "loaded_bytes": c.loaded_bytes, "hits": c.hits, "misses": c.misses, "evictions": c.evictions,
        },
        "limits": {
            "max_body_bytes": state.limits.max_body_bytes, "max_pixels": state.limits.max_pixels,
            "max_top": state.limits.max_top,
        },
    }))
}

async fn health(State(state): State<Shared>) -> Json<serde_json::Value> {
    Json(serde_json::json!({"status": "ok", "snapshot": state.snapshots.current().manifest.snapshot}))
}

async fn metrics_text(State(state): State<Shared>) -> impl IntoResponse {
    let s = state.snapshots.current();
    let c = s.cache_stats();
    let m = &state.metrics;
    m.cache_resident_bytes.set(c.resident_bytes as i64);
    m.cache_budget_bytes.set(c.budget_bytes as i64);
    m.cache_levels.set(c.levels as i64);
    m.snapshot.set(s.manifest.snapshot as i64);
    (
        [(
            header::CONTENT_TYPE,
            "application/openmetrics-text; version=1.0.0; charset=utf-8",
        )],
        m.encode(),
    )
}
