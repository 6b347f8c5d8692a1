//! `hevpr encode`: height and place descriptors of any images, to Parquet or JSON.

use super::CliResult;
use clap::Args;
use hevpr::encoder::{preprocess, Encoder};
use std::path::PathBuf;
use std::process::ExitCode;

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
}

pub fn run(a: EncodeArgs) -> CliResult {
    if a.out.is_none() && !a.json {
        return Err("encode: give --out FILE.parquet or --json".into());
    }
    let enc = Encoder::load(&a.weights)?;
    let images = preprocess::open_all(&a.images)?;
    let d = enc.encode_images(&images, a.batch_size)?;
    let names: Vec<String> = a.images.iter().map(|p| p.display().to_string()).collect();
    if a.json {
        let rows: Vec<_> = names
            .iter()
            .enumerate()
            .map(|(i, n)| {
                serde_json::json!({
                    "image": n,
                    "height": &d.height[i * d.height_dim..(i + 1) * d.height_dim],
                    "place": &d.place[i * d.place_dim..(i + 1) * d.place_dim],
                })
            })
            .collect();
        println!(
            "{}",
            serde_json::to_string(&serde_json::json!({"encoder": enc.identity, "descriptors": rows}))?
        );
        return Ok(ExitCode::SUCCESS);
    }
    let out = a.out.expect("checked above");
    hevpr::shards::write_descriptor_table(
        &out,
        names,
        Vec::new(),
        (&d.height, d.height_dim),
        (&d.place, d.place_dim),
        &serde_json::to_string(&enc.identity)?,
    )?;
    println!("wrote {} descriptors to {}", a.images.len(), out.display());
    Ok(ExitCode::SUCCESS)
}
