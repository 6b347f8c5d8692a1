//! Writing shards: one RecordBatch per file against the schema, written aside and renamed.

use super::{col, height_schema, meta, place_schema, square_wkb, ShardError, SHARD_ROWS};
use crate::checksum::sha256_hex;
use crate::error::{AtPath, FileProblem};
use crate::shards::DescriptorDtype;
use crate::staging::write_atomic;
use arrow::array::{
    Array, ArrayRef, BinaryArray, FixedSizeListArray, Float16Array, Float32Array, Float64Array, RecordBatch,
    StringArray, UInt32Array,
};
use arrow::datatypes::{DataType, Field, SchemaRef};
use parquet::arrow::ArrowWriter;
use parquet::basic::Compression;
use parquet::file::metadata::KeyValue;
use parquet::file::properties::{EnabledStatistics, WriterProperties, WriterVersion};
use parquet::schema::types::ColumnPath;
use serde::{Deserialize, Serialize};
use std::path::Path;
use std::sync::Arc;

/// One tile of a place shard: every column but the descriptor.
#[derive(Debug, Clone, PartialEq)]
pub struct PlaceRecord {
    pub tile_id: String,
    pub level: u32,
    pub height_m: f64,
    pub footprint_m: f64,
    pub x: f64,
    pub y: f64,
    pub lon: f64,
    pub lat: f64,
    pub source: String,
    pub source_date: Option<String>,
    pub source_fingerprint: String,
}

/// One sample of a height shard.
#[derive(Debug, Clone, PartialEq)]
pub struct HeightRecord {
    pub sample_id: String,
    pub level: u32,
    pub height_m: f64,
    pub footprint_m: f64,
    pub x: f64,
    pub y: f64,
    pub source: String,
    /// Hash of the sample's pixels.
    pub source_fingerprint: String,
}

/// A written shard.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ShardInfo {
    /// File name inside the directory it was written to.
    pub path: String,
    pub rows: usize,
    pub bytes: u64,
    pub sha256: String,
}

fn descriptor_column(
    values: &[f32],
    dims: usize,
    dtype: DescriptorDtype,
) -> Result<ArrayRef, arrow::error::ArrowError> {
    let (item, data): (DataType, ArrayRef) = match dtype {
        DescriptorDtype::F16 => (
            DataType::Float16,
            Arc::new(Float16Array::from_iter_values(
                values.iter().map(|&v| half::f16::from_f32(v)),
            )),
        ),
        DescriptorDtype::F32 => (DataType::Float32, Arc::new(Float32Array::from(values.to_vec()))),
    };
    Ok(Arc::new(FixedSizeListArray::try_new(
        Arc::new(Field::new("item", item, false)),
        dims as i32,
        data,
        None,
    )?))
}

fn properties(kv: Vec<(String, String)>) -> WriterProperties {
    let descriptor = ColumnPath::new(vec![col::DESCRIPTOR.into(), "list".into(), "item".into()]);
    // Uncompressed v2 pages without dictionary or statistics on the descriptor column: descriptors
    // barely compress, and the fast loader copies those pages as they are.
    WriterProperties::builder()
        .set_writer_version(WriterVersion::PARQUET_2_0)
        .set_compression(Compression::UNCOMPRESSED)
        .set_max_row_group_row_count(Some(SHARD_ROWS))
        .set_column_dictionary_enabled(descriptor.clone(), false)
        // Version 2 pages would otherwise encode f16 (FIXED_LEN_BYTE_ARRAY) as DELTA_BYTE_ARRAY.
        .set_column_encoding(descriptor.clone(), parquet::basic::Encoding::PLAIN)
        .set_column_statistics_enabled(descriptor, EnabledStatistics::None)
        .set_key_value_metadata(Some(kv.into_iter().map(|(k, v)| KeyValue::new(k, v)).collect()))
        .build()
}

/// Encodes `batch` as a Parquet file in memory; `path` names the file in errors.
fn encode(path: &Path, schema: SchemaRef, batch: &RecordBatch, props: WriterProperties) -> Result<Vec<u8>, ShardError> {
    let mut w = ArrowWriter::try_new(Vec::new(), schema, Some(props)).at(path)?;
    w.write(batch).at(path)?;
    Ok(w.into_inner().at(path)?)
}

/// Writes `batch` into `dir` as `<stem>-<sha256 prefix>.parquet`, aside then renamed: the name changes
/// with the content, so a file an existing manifest lists is never replaced.
pub(super) fn write_file(
    dir: &Path,
    stem: &str,
    schema: SchemaRef,
    batch: RecordBatch,
    kv: Vec<(String, String)>,
) -> Result<ShardInfo, ShardError> {
    std::fs::create_dir_all(dir).at(dir)?;
    let bytes = encode(&dir.join(format!("{stem}.parquet")), schema, &batch, properties(kv))?;
    let sha = sha256_hex(&bytes);
    let name = format!("{stem}-{}.parquet", &sha[..16]);
    write_atomic(&dir.join(&name), &bytes)?;
    Ok(ShardInfo {
        path: name,
        rows: batch.num_rows(),
        bytes: bytes.len() as u64,
        sha256: sha,
    })
}

/// Common metadata of a shard.
pub fn shard_metadata(kind: &str, encoder_json: &str, epsg: u32, dims: usize) -> Vec<(String, String)> {
    vec![
        (meta::KIND.into(), kind.into()),
        (meta::ENCODER.into(), encoder_json.into()),
        (meta::EPSG.into(), epsg.to_string()),
        (meta::DIMS.into(), dims.to_string()),
    ]
}

/// A shard's descriptors: `rows x dims` L2-normalised values, row-major, stored as `dtype`.
#[derive(Debug, Clone, Copy)]
pub struct DescriptorColumn<'a> {
    pub values: &'a [f32],
    pub dims: usize,
    pub dtype: DescriptorDtype,
}

/// Writes a place shard: the records and their descriptors, with GeoParquet metadata for the footprint
/// polygons (`projjson` is the CRS of x and y).
pub fn write_place_shard(
    dir: &Path,
    stem: &str,
    rows: &[PlaceRecord],
    column: DescriptorColumn,
    mut kv: Vec<(String, String)>,
    projjson: &str,
) -> Result<ShardInfo, ShardError> {
    let DescriptorColumn {
        values: descriptors,
        dims,
        dtype,
    } = column;
    let path = &dir.join(stem);
    let schema = place_schema(dtype, dims);
    let geoms: Vec<Vec<u8>> = rows.iter().map(|r| square_wkb(r.x, r.y, r.footprint_m)).collect();
    let bbox = rows.iter().fold(
        [f64::INFINITY, f64::INFINITY, f64::NEG_INFINITY, f64::NEG_INFINITY],
        |b, r| {
            let h = r.footprint_m / 2.0;
            [
                b[0].min(r.x - h),
                b[1].min(r.y - h),
                b[2].max(r.x + h),
                b[3].max(r.y + h),
            ]
        },
    );
    let crs: serde_json::Value =
        serde_json::from_str(projjson).map_err(|e| ShardError::file(path, format!("PROJJSON: {e}")))?;
    let geo = serde_json::json!({
        "version": "1.1.0",
        "primary_column": col::GEOMETRY,
        "columns": {col::GEOMETRY: {"encoding": "WKB", "geometry_types": ["Polygon"], "crs": crs, "bbox": bbox}},
    });
    kv.push((meta::GEO.into(), geo.to_string()));
    let batch = RecordBatch::try_new(
        schema.clone(),
        vec![
            Arc::new(StringArray::from_iter_values(rows.iter().map(|r| r.tile_id.as_str()))),
            Arc::new(UInt32Array::from_iter_values(rows.iter().map(|r| r.level))),
            Arc::new(Float64Array::from_iter_values(rows.iter().map(|r| r.height_m))),
            Arc::new(Float64Array::from_iter_values(rows.iter().map(|r| r.footprint_m))),
            Arc::new(Float64Array::from_iter_values(rows.iter().map(|r| r.x))),
            Arc::new(Float64Array::from_iter_values(rows.iter().map(|r| r.y))),
            Arc::new(Float64Array::from_iter_values(rows.iter().map(|r| r.lon))),
            Arc::new(Float64Array::from_iter_values(rows.iter().map(|r| r.lat))),
            Arc::new(BinaryArray::from_iter_values(geoms.iter())),
            Arc::new(StringArray::from_iter_values(rows.iter().map(|r| r.source.as_str()))),
            Arc::new(StringArray::from_iter(rows.iter().map(|r| r.source_date.as_deref()))),
            Arc::new(StringArray::from_iter_values(
                rows.iter().map(|r| r.source_fingerprint.as_str()),
            )),
            descriptor_column(descriptors, dims, dtype).at(path)?,
        ],
    )
    .at(path)?;
    write_file(dir, stem, schema, batch, kv)
}

/// Writes a height shard.
pub fn write_height_shard(
    dir: &Path,
    stem: &str,
    rows: &[HeightRecord],
    descriptors: &[f32],
    dims: usize,
    dtype: DescriptorDtype,
    kv: Vec<(String, String)>,
) -> Result<ShardInfo, ShardError> {
    let path = &dir.join(stem);
    let schema = height_schema(dtype, dims);
    let batch = RecordBatch::try_new(
        schema.clone(),
        vec![
            Arc::new(StringArray::from_iter_values(rows.iter().map(|r| r.sample_id.as_str()))),
            Arc::new(UInt32Array::from_iter_values(rows.iter().map(|r| r.level))),
            Arc::new(Float64Array::from_iter_values(rows.iter().map(|r| r.height_m))),
            Arc::new(Float64Array::from_iter_values(rows.iter().map(|r| r.footprint_m))),
            Arc::new(Float64Array::from_iter_values(rows.iter().map(|r| r.x))),
            Arc::new(Float64Array::from_iter_values(rows.iter().map(|r| r.y))),
            Arc::new(StringArray::from_iter_values(rows.iter().map(|r| r.source.as_str()))),
            Arc::new(StringArray::from_iter_values(
                rows.iter().map(|r| r.source_fingerprint.as_str()),
            )),
            descriptor_column(descriptors, dims, dtype).at(path)?,
        ],
    )
    .at(path)?;
    write_file(dir, stem, schema, batch, kv)
}

/// A table of query or image descriptors (f32, not a database shard): the named images, `extra` columns
/// and the height and place descriptors, with `encoder_json` as `hevpr.encoder` metadata. Written aside
/// and renamed.
pub fn write_descriptor_table(
    path: &Path,
    images: Vec<String>,
    extra: Vec<(Field, ArrayRef)>,
    height: (&[f32], usize),
    place: (&[f32], usize),
    encoder_json: &str,
) -> Result<(), ShardError> {
    let vectors = |(values, dim): (&[f32], usize)| {
        let item = Arc::new(Field::new("item", DataType::Float32, false));
        FixedSizeListArray::try_new(item, dim as i32, Arc::new(Float32Array::from(values.to_vec())), None).at(path)
    };
    let (h, p) = (vectors(height)?, vectors(place)?);
    let mut fields = vec![Field::new(col::IMAGE, DataType::Utf8, false)];
    let mut columns: Vec<ArrayRef> = vec![Arc::new(StringArray::from(images))];
    for (f, c) in extra {
        fields.push(f);
        columns.push(c);
    }
    fields.push(Field::new(col::HEIGHT, h.data_type().clone(), false));
    fields.push(Field::new(col::PLACE, p.data_type().clone(), false));
    columns.push(Arc::new(h));
    columns.push(Arc::new(p));
    let schema = Arc::new(arrow::datatypes::Schema::new(fields));
    let batch = RecordBatch::try_new(schema.clone(), columns).at(path)?;
    let props = WriterProperties::builder()
        .set_key_value_metadata(Some(vec![KeyValue::new(
            meta::ENCODER.to_string(),
            encoder_json.to_string(),
        )]))
        .build();
    let bytes = encode(path, schema, &batch, props)?;
    Ok(write_atomic(path, &bytes)?)
}
