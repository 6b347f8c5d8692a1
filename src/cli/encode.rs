//! `hevpr encode`: height and place descriptors of any images, to Parquet or JSON.

use super::common::choice;
use super::common::Failures;
use super::CliResult;
use clap::Args;
use hevpr::encoder::{preprocess, Encoder, PrecisionChoice};
use std::path::PathBuf;

/// Encode images (JPEG, PNG, TIFF; 8 or 16 bit) into height and place descriptors.
///
/// Example: hevpr encode --weights models/default.safetensors a.png b.jpg --out desc.parquet
#[derive(Args, Debug)]
pub struct EncodeArgs {
    /// A project weights file (`hevpr weights import`).
    #[arg(long)]
    pub weights: PathBuf,
    /// Images to encode.
    #[arg(required = true)]
    pub images: Vec<PathBuf>,
    /// Write descriptors to this Parquet file (columns image, height, place).
    #[arg(long, conflicts_with = "json")]
    pub out: Option<PathBuf>,
    /// Print descriptors as JSON.
    #[arg(long)]
    pub json: bool,
    /// Images per forward pass.
    #[arg(long, default_value_t = 16)]
    pub batch_size: usize,
    /// Stop at the first image that cannot be read (by default it is reported and the rest go on).
    #[arg(long)]
    pub fail_fast: bool,
    /// The encoder's arithmetic: auto takes bf16 (Intel MKL) on CPUs with AMX or AVX512-BF16.
    #[arg(long, value_parser = choice::<PrecisionChoice>(), default_value_t = PrecisionChoice::Auto)]
    pub precision: PrecisionChoice,
}

pub fn run(a: EncodeArgs) -> CliResult {
    if a.out.is_none() && !a.json {
        return Err("encode: give --out FILE.parquet or --json".into());
    }
    let precision = a.precision.resolve()?;
    let enc = Encoder::load_with(&a.weights, precision)?;
    let mut failures = Failures::default();
    let mut images = Vec::new();
    let mut names = Vec::new();
    for (path, r) in a.images.iter().zip(preprocess::open_each(&a.images)) {
        match r {
            Ok(img) => {
                images.push(img);
                names.push(path.display().to_string());
            }
            Err(e) if a.fail_fast => return Err(e.into()),
            Err(e) => failures.add(path, e),
        }
    }
    if images.is_empty() {
        return Err("encode: no image could be read".into());
    }
    let d = enc.encode_images(&images, a.batch_size)?;
    if a.json {
        let rows: Vec<_> = names
            .iter()
            .enumerate()
            .map(|(i, n)| {
                serde_json::json!({
                    "image": n,
                    "height": d.height_row(i),
                    "place": d.place_row(i),
                })
            })
            .collect();
        println!(
            "{}",
            serde_json::to_string(
                &serde_json::json!({"encoder": enc.identity, "precision": enc.precision, "descriptors": rows, "failed": failures.to_json()})
            )?
        );
        return Ok(failures.exit_code());
    }
    let out = a.out.expect("checked above");
    let count = names.len();
    hevpr::shards::write_descriptor_table(
        &out,
        names,
        Vec::new(),
        (&d.height, d.height_dim),
        (&d.place, d.place_dim),
        &serde_json::to_string(&enc.identity)?,
    )?;
    println!("wrote {count} descriptors to {}", out.display());
    Ok(failures.exit_code())
}
