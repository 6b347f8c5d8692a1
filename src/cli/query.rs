//! `hevpr query`: two-stage lookups of images in a database.

use super::common::{human_bytes, Failures, SearchArgs};
use super::CliResult;
use clap::Args;
use hevpr::encoder::preprocess;
use hevpr::heading::{self, Heading, HeadingSource};
use hevpr::search::{LookupOptions, QueryBatch, QueryPhoto, Searcher, DEFAULT_ROTATIONS, MAX_ROTATIONS};
use hevpr::units::Degrees;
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
    /// Height hits whose distinct levels are searched (K).
    #[arg(long, default_value_t = LookupOptions::DEFAULT.heights_top)]
    pub heights_top: usize,
    /// Place hits returned (N).
    #[arg(long, default_value_t = LookupOptions::DEFAULT.top)]
    pub top: usize,
    /// Search every level.
    #[arg(long)]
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
    /// photo's XMP heading (DJI GimbalYawDegree, else FlightYawDegree) is used, else a rotation search.
    #[arg(long, value_name = "DEG", allow_negative_numbers = true, value_parser = parse_heading)]
    pub yaw_deg: Option<Degrees>,
    /// Rotations searched when a photo's heading is unknown (1: search it as it is).
    #[arg(long, default_value_t = DEFAULT_ROTATIONS as u16, value_parser = clap::value_parser!(u16).range(1..=MAX_ROTATIONS as i64))]
    pub rotations: u16,
}

fn parse_heading(s: &str) -> Result<Degrees, String> {
    let v: f64 = s.parse().map_err(|_| format!("{s:?} is not a number of degrees"))?;
    heading::check(v)
}

pub fn run(a: QueryArgs) -> CliResult {
    if a.batch_size == 0 || a.top == 0 || a.heights_top == 0 {
        return Err("--batch-size, --top and --heights-top must be at least 1".into());
    }
    if a.yaw_deg.is_some() && a.images.len() != 1 {
        return Err("--yaw-deg: gives the heading of one image; query the others separately".into());
    }
    let explicit = a.yaw_deg.map(|d| Heading::new(d, HeadingSource::Explicit));
    let locator = a.search.open(&a.db)?;
    let searcher = locator.searcher();
    let opts = LookupOptions {
        heights_top: a.heights_top,
        top: a.top,
        full: a.full,
    };
    let mut answers = Vec::new();
    let mut failures = Failures::default();
    for paths in a.images.chunks(a.batch_size) {
        let mut photos = Vec::new();
        let mut good = Vec::new();
        for (path, r) in paths.iter().zip(preprocess::open_photos(paths)) {
            match r {
                Ok(p) => {
                    photos.push(QueryPhoto::new(p, explicit, a.rotations as usize));
                    good.push(path);
                }
                Err(e) if a.fail_fast => return Err(e.into()),
                Err(e) => failures.add(path, e),
            }
        }
        let q = QueryBatch::encode(locator.encoder(), &photos, a.batch_size)?;
        for (path, ans) in good.into_iter().zip(q.answer(searcher, &vec![opts; q.len()])?) {
            if let Some(note) = &ans.heading_note {
                eprintln!("hevpr: {}: {note}", path.display());
            }
            if !a.json {
                print_table(searcher, path, &ans);
            }
            let mut v = serde_json::to_value(ans.view(&searcher.manifest))?;
            v["image"] = serde_json::json!(path);
            answers.push(v);
        }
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

fn print_table(searcher: &Searcher, path: &std::path::Path, ans: &hevpr::search::Answer) {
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
