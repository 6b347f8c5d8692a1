//! `hevpr query`: two-stage lookups of images in a database.

use super::common::{human_bytes, Failures, PhotoArgs, SearchArgs};
use super::CliResult;
use clap::Args;
use hevpr::heading::{self, Heading, HeadingSource};
use hevpr::localise::{Localisation, LocatedView, Refiner, DEFAULT_CANDIDATES};
use hevpr::photo::open_photos;
use hevpr::search::{LookupOptions, QueryBatch, QueryPhoto, Searcher, DEFAULT_ROTATIONS, MAX_ROTATIONS};
use hevpr::units::Degrees;
use hevpr::units::Epsg;
use std::path::PathBuf;

/// Find where photos were taken: the height stage picks levels, the place stage searches them.
///
/// Example: hevpr query build/sample-db photo.jpg --heights-top 5 --top 5
#[derive(Args, Debug)]
#[command(next_help_heading = "Search")]
pub struct QueryArgs {
    /// The database directory.
    pub db: PathBuf,
    /// Query images (JPEG, PNG, TIFF).
    #[arg(required = true)]
    pub images: Vec<PathBuf>,
    #[command(flatten)]
    pub search: SearchArgs,
    #[command(flatten)]
    pub photo: PhotoArgs,
    /// Height hits whose distinct levels are searched (K) [default: the database's self-check choice, else
    /// 5].
    #[arg(long)]
    pub heights_top: Option<usize>,
    /// Place hits returned (N).
    #[arg(long, default_value_t = LookupOptions::DEFAULT.top)]
    pub top: usize,
    /// Search every level (the default where the database's self-check chose it).
    #[arg(long, conflicts_with = "heights_top")]
    pub full: bool,
    /// Images per encoder batch; a batch is also searched as one matrix product per level.
    #[arg(long, default_value_t = 16)]
    pub batch_size: usize,
    /// Print JSON.
    #[arg(long)]
    pub json: bool,
    /// Stop at the first image that cannot be read (by default it is reported and the rest go on).
    #[arg(long)]
    pub fail_fast: bool,
    /// The photo's heading: degrees clockwise from north to its top edge (one image only). Without it the
    /// heading of the photo's metadata is used (the gimbal's yaw, else the airframe's, else EXIF
    /// GPSImgDirection), else a rotation search.
    #[arg(long, value_name = "DEG", allow_negative_numbers = true, value_parser = parse_heading)]
    pub yaw_deg: Option<Degrees>,
    /// Rotations searched when a photo's heading is unknown (1: search it as it is).
    #[arg(long, default_value_t = DEFAULT_ROTATIONS as u16, value_parser = clap::value_parser!(u16).range(1..=MAX_ROTATIONS as i64))]
    pub rotations: u16,
    /// Candidates refined against the database's map for a position, heading and height (0: answer
    /// with the top tile).
    #[arg(long, value_name = "K", default_value_t = DEFAULT_CANDIDATES, value_parser = super::eval::parse_refine)]
    pub refine: usize,
    /// Write the answers as GeoJSON (WGS 84): a point and a footprint per photo.
    #[arg(long, value_name = "FILE")]
    pub out: Option<PathBuf>,
}

fn parse_heading(s: &str) -> Result<Degrees, String> {
    let v: f64 = s.parse().map_err(|_| format!("{s:?} is not a number of degrees"))?;
    heading::check(v)
}

pub fn run(a: QueryArgs) -> CliResult {
    if a.batch_size == 0 || a.top == 0 || a.heights_top == Some(0) {
        return Err("--batch-size, --top and --heights-top must be at least 1".into());
    }
    if a.yaw_deg.is_some() && a.images.len() != 1 {
        return Err("--yaw-deg: gives the heading of one image; query the others separately".into());
    }
    let locator = a.search.open(&a.db)?;
    let searcher = locator.searcher();
    let mut photo_opts = a.photo.options(searcher.manifest.camera, a.rotations as usize)?;
    photo_opts.heading = a.yaw_deg.map(|d| Heading::new(d, HeadingSource::Explicit));
    let refiner = Refiner::open(&a.db, &searcher.manifest);
    let mut features = Vec::new();
    let defaults = LookupOptions::for_database(&searcher.manifest);
    let opts = LookupOptions {
        heights_top: a.heights_top.unwrap_or(defaults.heights_top),
        top: a.top,
        full: a.full || (defaults.full && a.heights_top.is_none()),
        use_prior: true,
    };
    let mut answers = Vec::new();
    let mut failures = Failures::default();
    for paths in a.images.chunks(a.batch_size) {
        let mut photos = Vec::new();
        let mut good = Vec::new();
        for (path, r) in paths.iter().zip(open_photos(paths)) {
            let framed = r.and_then(|p| {
                QueryPhoto::from_photo(p, &photo_opts).map_err(|e| hevpr::error::FileError::new(path, e))
            });
            match framed {
                Ok(p) => {
                    photos.push(p);
                    good.push(path);
                }
                Err(e) if a.fail_fast => return Err(e.into()),
                Err(e) => failures.add(path, e),
            }
        }
        let q = QueryBatch::encode(locator.encoder(), &photos, a.batch_size)?;
        let found = q.answer(searcher, &vec![opts; q.len()])?;
        for ((path, ans), photo) in good.into_iter().zip(found).zip(&photos) {
            if let Some(note) = &ans.heading_note {
                eprintln!("hevpr: {}: {note}", path.display());
            }
            let l = refiner.localise(photo.refine_view(), &ans, a.refine);
            if !a.json {
                print_table(searcher, path, &ans, &l);
            }
            let view = LocatedView {
                answer: ans.view(&searcher.manifest),
                localisation: l.view(),
            };
            let mut v = serde_json::to_value(view)?;
            v["image"] = serde_json::json!(path);
            if let Some(t) = truth(searcher, photo, (&ans, &l), path)? {
                if !a.json {
                    println!("  {}", t["said"].as_str().unwrap_or_default());
                }
                v["truth"] = t;
            }
            answers.push(v);
            features.extend(geojson_features(path, &l, searcher.manifest.epsg)?);
        }
    }
    if let Some(out) = &a.out {
        let fc = serde_json::json!({"type": "FeatureCollection", "features": features});
        hevpr::staging::write_atomic(out, serde_json::to_string_pretty(&fc)?.as_bytes())?;
    }
    if a.json {
        let out = serde_json::json!({
            "db": a.db, "snapshot": searcher.manifest.snapshot, "epsg": searcher.manifest.epsg,
            "answers": answers, "failed": failures.to_json(),
        });
        println!("{}", serde_json::to_string_pretty(&out)?);
    }
    Ok(failures.exit_code())
}

/// The photo's own GPS position in the database's CRS and the answer's distance from it, or why it
/// cannot be compared (outside the database's area).
fn truth(
    searcher: &Searcher,
    photo: &QueryPhoto,
    (answer, l): (&hevpr::search::Answer, &Localisation),
    path: &std::path::Path,
) -> Result<Option<serde_json::Value>, Box<dyn std::error::Error>> {
    let Some(gps) = photo.framing.as_ref().and_then(|f| f.gps.clone()) else {
        return Ok(None);
    };
    let m = &searcher.manifest;
    let ll = (gps.value.lon.0, gps.value.lat.0);
    let xy = hevpr::imagery::transform_points(Epsg::WGS84, Epsg(m.epsg), &[ll], path)?[0];
    let source = format!("the photo's GPS position, {}", gps.source);
    let t = hevpr::localise::TruthView::compare(m, (xy, ll), source, answer, l);
    Ok(Some(serde_json::to_value(t)?))
}

/// A photo's answer as GeoJSON features in WGS 84: its position (a point) and its footprint.
fn geojson_features(
    path: &std::path::Path,
    l: &Localisation,
    epsg: u32,
) -> Result<Vec<serde_json::Value>, Box<dyn std::error::Error>> {
    if !l.x_m.is_finite() {
        return Ok(Vec::new());
    }
    let corners: Vec<(f64, f64)> = l.footprint.iter().map(|c| (c[0], c[1])).collect();
    let ring = hevpr::imagery::transform_points(hevpr::units::Epsg(epsg), hevpr::units::Epsg::WGS84, &corners, path)?;
    let mut ring: Vec<[f64; 2]> = ring.into_iter().map(|(x, y)| [x, y]).collect();
    if let Some(&first) = ring.first() {
        ring.push(first);
    }
    let props = serde_json::json!({
        "image": path, "refined": l.refined, "reason": l.reason.as_ref().map(|r| r.to_string()),
        "heading_deg": l.heading.deg, "height_m": l.height_m, "confidence": l.confidence,
        "inliers": l.inliers, "rank": l.rank, "x_m": l.x_m, "y_m": l.y_m, "epsg": epsg,
    });
    let mut out = vec![serde_json::json!({
        "type": "Feature", "properties": {"kind": "position", "answer": props.clone()},
        "geometry": {"type": "Point", "coordinates": [l.lon, l.lat]},
    })];
    if ring.len() >= 4 {
        out.push(serde_json::json!({
            "type": "Feature", "properties": {"kind": "footprint", "answer": props},
            "geometry": {"type": "Polygon", "coordinates": [ring]},
        }));
    }
    Ok(out)
}

fn print_table(searcher: &Searcher, path: &std::path::Path, ans: &hevpr::search::Answer, l: &Localisation) {
    let levels: Vec<String> = ans
        .levels_searched
        .iter()
        .map(|&l| format!("{:.0}", searcher.manifest.levels[l].centre_m))
        .collect();
    let t = ans.times;
    let heading = match ans.heading.deg {
        Some(d) => format!("heading {d:.1} deg ({})", ans.heading.source.name()),
        None => "heading none (searched as taken)".to_string(),
    };
    println!(
        "{}: {heading}, searched levels {} m{} ({}), encode {:.0} ms, height {:.1} ms, place {:.1} ms",
        path.display(),
        levels.join(", "),
        if ans.fallback {
            " (no predicted level exists: all levels)"
        } else {
            ""
        },
        human_bytes(ans.bytes_searched),
        t.encode_ms,
        t.height_ms,
        t.place_ms
    );
    if let Some(f) = &ans.framing {
        println!(
            "  photo: focal {:.1} px ({}); {}",
            f.camera.focal_px,
            f.camera.focal_source,
            f.actions.join("; ")
        );
        for n in &f.notes {
            println!("  note: {n}");
        }
    }
    if let Some(p) = &ans.prior {
        let m = |ls: &[usize]| {
            let v: Vec<String> = ls
                .iter()
                .map(|&l| format!("{:.0}", searcher.manifest.levels[l].centre_m))
                .collect();
            v.join(", ")
        };
        let own = if p.height_stage_levels.is_empty() {
            "every level of the prior's is searched (full search)".to_string()
        } else {
            format!("the height stage alone picks {} m", m(&p.height_stage_levels))
        };
        println!(
            "  height prior {:.0} +- {:.0} m ({}): levels {} m; {own}{}",
            p.prior.height_m,
            p.prior.tolerance_m,
            p.prior.source,
            m(&p.levels),
            p.note.as_ref().map_or(String::new(), |n| format!(" ({n})"))
        );
    }
    let heading = l.heading.deg.map_or("none".into(), |d| format!("{d:.1} deg"));
    if l.refined {
        println!(
            "  position {:.6}, {:.6} (x {:.1}, y {:.1}), heading {heading} (fitted), height {:.0} m, confidence {:.2} ({} inliers, candidate {})",
            l.lat, l.lon, l.x_m, l.y_m, l.height_m, l.confidence, l.inliers, l.rank
        );
    } else if l.x_m.is_finite() {
        let why = l.reason.as_ref().map_or(String::new(), |r| format!(": {r}"));
        println!(
            "  position {:.6}, {:.6} (the top tile's centre), confidence {:.2}; not refined{why}",
            l.lat, l.lon, l.confidence
        );
    }
    println!(
        "  {:>4} {:<20} {:>8} {:>12} {:>12} {:>11} {:>10} {:>7}",
        "rank", "tile_id", "height_m", "x", "y", "lon", "lat", "score"
    );
    for (k, h) in ans.hits.iter().enumerate() {
        let r = &h.record;
        println!(
            "  {:>4} {:<20} {:>8.0} {:>12.1} {:>12.1} {:>11.6} {:>10.6} {:>7.4}",
            k + 1,
            r.tile_id,
            r.height_m,
            r.x,
            r.y,
            r.lon,
            r.lat,
            h.score
        );
    }
}
