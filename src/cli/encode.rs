//! `hevpr encode`: height and place descriptors of any images, to Parquet or JSON.

use super::CliResult;
use arrow::array::{Array, FixedSizeListArray, Float32Array, RecordBatch, StringArray};
use arrow::datatypes::{DataType, Field, Schema};
use clap::Args;
use hevpr::encoder::{preprocess, Encoder};
use parquet::arrow::ArrowWriter;
use parquet::file::metadata::KeyValue;
use parquet::file::properties::WriterProperties;
use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::Arc;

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

fn vectors(values: &[f32], dim: usize) -> Result<FixedSizeListArray, arrow::error::ArrowError> {
    let field = Arc::new(Field::new("item", DataType::Float32, false));
    FixedSizeListArray::try_new(field, dim as i32, Arc::new(Float32Array::from(values.to_vec())), None)
}

pub fn run(a: EncodeArgs) -> CliResult {
    if a.out.is_none() && !a.json {
        return Err("encode: give --out FILE.parquet or --json".into());
    }
    let enc = Encoder::load(&a.weights)?;
    let images = a
        .images
        .iter()
        .map(|p| preprocess::open(p).map_err(|e| format!("{}: {e}", p.display())))
        .collect::<Result<Vec<_>, _>>()?;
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
    let height = vectors(&d.height, d.height_dim)?;
    let place = vectors(&d.place, d.place_dim)?;
    let schema = Arc::new(Schema::new(vec![
        Field::new("image", DataType::Utf8, false),
        Field::new("height", height.data_type().clone(), false),
        Field::new("place", place.data_type().clone(), false),
    ]));
    let batch = RecordBatch::try_new(
        schema.clone(),
        vec![Arc::new(StringArray::from(names)), Arc::new(height), Arc::new(place)],
    )?;
    let meta = vec![KeyValue::new(
        "hevpr.encoder".to_string(),
        serde_json::to_string(&enc.identity)?,
    )];
    let props = WriterProperties::builder().set_key_value_metadata(Some(meta)).build();
    let tmp = out.with_extension("parquet.partial");
    let mut w = ArrowWriter::try_new(
        std::fs::File::create(&tmp).map_err(|e| format!("{}: {e}", tmp.display()))?,
        schema,
        Some(props),
    )?;
    w.write(&batch)?;
    w.close()?;
    std::fs::rename(&tmp, &out).map_err(|e| format!("{}: {e}", out.display()))?;
    println!("wrote {} descriptors to {}", a.images.len(), out.display());
    Ok(ExitCode::SUCCESS)
}
