//! `hevpr query`: two-stage lookups of images in a database.

use super::CliResult;
use clap::Args;
use hevpr::encoder::{preprocess, Encoder};
use hevpr::search::Searcher;
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Instant;

/// Find where photos were taken: the height stage picks levels, the place stage searches them.
///
/// Example: hevpr query build/sample-db photo.jpg --heights-top 5 --top 5
#[derive(Args, Debug)]
pub struct QueryArgs {
    /// The database directory.
    pub db: PathBuf,
    /// Query images (JPEG, PNG, TIFF).
    #[arg(required = true)]
    pub images: Vec<PathBuf>,
    /// The encoder weights the database was built with (checked against its manifest).
    #[arg(long, default_value = "models/default.safetensors")]
    pub weights: PathBuf,
    /// Height hits whose distinct levels are searched.
    #[arg(long, default_value_t = 5)]
    pub heights_top: usize,
    /// Place hits returned.
    #[arg(long, default_value_t = 5)]
    pub top: usize,
    /// Search every level.
    #[arg(long)]
    pub full: bool,
    /// Images per encoder batch.
    #[arg(long, default_value_t = 16)]
    pub batch_size: usize,
    /// Print JSON.
    #[arg(long)]
    pub json: bool,
}

pub fn run(a: QueryArgs) -> CliResult {
    let searcher = Searcher::open(&a.db)?;
    let enc = Encoder::load(&a.weights)?;
    if enc.identity.weights_sha256 != searcher.manifest.encoder.weights_sha256 {
        return Err(format!(
            "{}: --weights: sha256 {} is not the encoder {} was built with ({})",
            a.weights.display(),
            enc.identity.weights_sha256,
            a.db.display(),
            searcher.manifest.encoder.weights_sha256
        )
        .into());
    }
    let images = a
        .images
        .iter()
        .map(|p| preprocess::open(p).map_err(|e| format!("{}: {e}", p.display())))
        .collect::<Result<Vec<_>, _>>()?;
    let t = Instant::now();
    let d = enc.encode_images(&images, a.batch_size)?;
    let encode_ms = t.elapsed().as_secs_f64() * 1e3 / images.len() as f64;
    let mut answers = Vec::new();
    for (i, path) in a.images.iter().enumerate() {
        let h = &d.height[i * d.height_dim..(i + 1) * d.height_dim];
        let p = &d.place[i * d.place_dim..(i + 1) * d.place_dim];
        let t = Instant::now();
        let ans = searcher.locate(h, p, a.heights_top, a.top, a.full)?;
        let search_ms = t.elapsed().as_secs_f64() * 1e3;
        if !a.json {
            let levels: Vec<String> = ans
                .levels_searched
                .iter()
                .map(|&l| format!("{:.0}", searcher.manifest.levels[l].centre_m))
                .collect();
            println!(
                "{}: searched levels {} m{} ({} bytes), encode {encode_ms:.0} ms, search {search_ms:.1} ms",
                path.display(),
                levels.join(", "),
                if ans.fallback {
                    " (no predicted level exists: all levels)"
                } else {
                    ""
                },
                ans.bytes_searched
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
        answers.push(serde_json::json!({
            "image": path,
            "levels_searched": ans.levels_searched,
            "fallback": ans.fallback,
            "bytes_searched": ans.bytes_searched,
            "time_ms": {"encode": encode_ms, "search": search_ms},
            "hits": ans.hits.iter().map(|h| serde_json::json!({
                "tile_id": h.record.tile_id, "level": h.record.level, "height_m": h.record.height_m,
                "x": h.record.x, "y": h.record.y, "lon": h.record.lon, "lat": h.record.lat,
                "footprint_m": h.record.footprint_m, "score": h.score,
            })).collect::<Vec<_>>(),
        }));
    }
    if a.json {
        println!(
            "{}",
            serde_json::to_string_pretty(
                &serde_json::json!({"db": a.db, "epsg": searcher.manifest.epsg, "answers": answers})
            )?
        );
    }
    Ok(ExitCode::SUCCESS)
}
