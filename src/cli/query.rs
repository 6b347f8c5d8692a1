//! `hevpr query`: two-stage lookups of images in a database.

use super::CliResult;
use clap::Args;
use hevpr::encoder::{preprocess, Encoder};
use hevpr::search::{LookupOptions, Queries, Searcher};
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Instant;

/// Options shared by the commands that search a database.
#[derive(Args, Debug, Clone)]
pub struct SearchArgs {
    /// The encoder weights the database was built with (checked against its manifest).
    #[arg(long, default_value = "models/default.safetensors")]
    pub weights: PathBuf,
    /// Level matrices held in memory at once (least recently used evicted), e.g. 512MiB or 4GiB.
    #[arg(long, default_value = "4GiB", value_name = "BYTES")]
    pub memory_budget: bytesize::ByteSize,
}

impl SearchArgs {
    /// Opens the database and the encoder, refusing weights other than the ones it was built with.
    pub fn open(&self, db: &std::path::Path) -> Result<(Searcher, Encoder), Box<dyn std::error::Error>> {
        let searcher = Searcher::open_with_budget(db, self.memory_budget.as_u64())?;
        let enc = Encoder::load(&self.weights)?;
        if enc.identity.weights_sha256 != searcher.manifest.encoder.weights_sha256 {
            return Err(format!(
                "{}: --weights: sha256 {} is not the encoder {} was built with ({})",
                self.weights.display(),
                enc.identity.weights_sha256,
                db.display(),
                searcher.manifest.encoder.weights_sha256
            )
            .into());
        }
        Ok((searcher, enc))
    }
}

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
    #[command(flatten)]
    pub search: SearchArgs,
    /// Height hits whose distinct levels are searched (K).
    #[arg(long, default_value_t = 5)]
    pub heights_top: usize,
    /// Place hits returned (N).
    #[arg(long, default_value_t = 5)]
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
}

pub fn run(a: QueryArgs) -> CliResult {
    if a.batch_size == 0 || a.top == 0 || a.heights_top == 0 {
        return Err("--batch-size, --top and --heights-top must be at least 1".into());
    }
    let (searcher, enc) = a.search.open(&a.db)?;
    let opts = LookupOptions {
        heights_top: a.heights_top,
        top: a.top,
        full: a.full,
    };
    let mut answers = Vec::new();
    for paths in a.images.chunks(a.batch_size) {
        let images = preprocess::open_all(paths)?;
        let t = Instant::now();
        let d = enc.encode_images(&images, a.batch_size)?;
        let encode_ms = t.elapsed().as_secs_f64() * 1e3 / images.len() as f64;
        let q = Queries {
            height: &d.height,
            place: &d.place,
            count: images.len(),
        };
        for (path, mut ans) in paths.iter().zip(searcher.locate_batch(q, opts)?) {
            ans.times.encode_ms = encode_ms;
            if !a.json {
                print_table(&searcher, path, &ans);
            }
            let mut v = ans.to_json(&searcher.manifest);
            v["image"] = serde_json::json!(path);
            answers.push(v);
        }
    }
    if a.json {
        let out = serde_json::json!({
            "db": a.db, "snapshot": searcher.manifest.snapshot, "epsg": searcher.manifest.epsg,
            "answers": answers,
        });
        println!("{}", serde_json::to_string_pretty(&out)?);
    }
    Ok(ExitCode::SUCCESS)
}

fn print_table(searcher: &Searcher, path: &std::path::Path, ans: &hevpr::search::Answer) {
    let levels: Vec<String> = ans
        .levels_searched
        .iter()
        .map(|&l| format!("{:.0}", searcher.manifest.levels[l].centre_m))
        .collect();
    let t = ans.times;
    println!(
        "{}: searched levels {} m{} ({}), encode {:.0} ms, height {:.1} ms, place {:.1} ms",
        path.display(),
        levels.join(", "),
        if ans.fallback {
            " (no predicted level exists: all levels)"
        } else {
            ""
        },
        super::plan::human_bytes(ans.bytes_searched),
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
