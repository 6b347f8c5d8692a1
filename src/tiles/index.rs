//! The tile index: one Parquet file listing every written tile with its ground position and provenance.

use super::{TileRecord, TilesError};
use crate::error::{AtPath, FileProblem};
use crate::names::col;
use crate::units::{Degrees, Epsg, Metres};
use arrow::array::{Array, Float64Array, Int32Array, RecordBatch, StringArray, UInt32Array};
use arrow::datatypes::{DataType, Field, Schema, SchemaRef};
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use parquet::arrow::ArrowWriter;
use parquet::file::metadata::KeyValue;
use parquet::file::properties::WriterProperties;
use std::collections::HashMap;
use std::path::Path;
use std::sync::{Arc, LazyLock};

/// File name of the tile index inside a tile set.
pub const TILE_INDEX_FILE: &str = "tiles.parquet";

static SCHEMA: LazyLock<SchemaRef> = LazyLock::new(|| {
    let f = |name: &str, dt: DataType, doc: &str| {
        Field::new(name, dt, false).with_metadata(HashMap::from([("description".to_string(), doc.to_string())]))
    };
    Arc::new(Schema::new(vec![
        f(
            col::TILE_ID,
            DataType::Utf8,
            "stable id h<centre height m>-r<row>-c<col>",
        ),
        f(col::LEVEL, DataType::UInt32, "level index, 0 = lowest"),
        f(col::HEIGHT_M, DataType::Float64, "level centre height, metres"),
        f(col::FOOTPRINT_M, DataType::Float64, "tile side on the ground, metres"),
        f(col::X, DataType::Float64, "tile centre easting, metres, in epsg"),
        f(col::Y, DataType::Float64, "tile centre northing, metres, in epsg"),
        f(col::EPSG, DataType::Int32, "EPSG code of the metric CRS of x and y"),
        f(col::LON, DataType::Float64, "tile centre longitude, degrees WGS 84"),
        f(col::LAT, DataType::Float64, "tile centre latitude, degrees WGS 84"),
        f(
            col::SOURCE,
            DataType::Utf8,
            "names of the imagery sources with valid pixels, mosaic order, ';'-separated",
        ),
        f(col::VALID_FRACTION, DataType::Float64, "fraction of valid pixels"),
        f(col::PATH, DataType::Utf8, "image path relative to the tile set"),
    ]))
});

/// The tile index schema (defined once).
pub fn tile_index_schema() -> SchemaRef {
    SCHEMA.clone()
}

/// Writes the tile index to `path` with `metadata` as Parquet key-value metadata.
pub(super) fn write_tile_index(
    path: &Path,
    rows: &[TileRecord],
    metadata: Vec<(String, String)>,
) -> Result<(), TilesError> {
    let batch = RecordBatch::try_new(
        tile_index_schema(),
        vec![
            Arc::new(StringArray::from_iter_values(rows.iter().map(|r| r.tile_id.as_str()))),
            Arc::new(UInt32Array::from_iter_values(rows.iter().map(|r| r.level))),
            Arc::new(Float64Array::from_iter_values(rows.iter().map(|r| r.height_m.0))),
            Arc::new(Float64Array::from_iter_values(rows.iter().map(|r| r.footprint_m.0))),
            Arc::new(Float64Array::from_iter_values(rows.iter().map(|r| r.x.0))),
            Arc::new(Float64Array::from_iter_values(rows.iter().map(|r| r.y.0))),
            Arc::new(Int32Array::from_iter_values(rows.iter().map(|r| r.epsg.0 as i32))),
            Arc::new(Float64Array::from_iter_values(rows.iter().map(|r| r.lon.0))),
            Arc::new(Float64Array::from_iter_values(rows.iter().map(|r| r.lat.0))),
            Arc::new(StringArray::from_iter_values(rows.iter().map(|r| r.source.as_str()))),
            Arc::new(Float64Array::from_iter_values(rows.iter().map(|r| r.valid_fraction))),
            Arc::new(StringArray::from_iter_values(rows.iter().map(|r| r.path.as_str()))),
        ],
    )
    .at(path)?;
    let kv = metadata.into_iter().map(|(k, v)| KeyValue::new(k, v)).collect();
    let props = WriterProperties::builder().set_key_value_metadata(Some(kv)).build();
    let file = std::fs::File::create(path).at(path)?;
    let mut writer = ArrowWriter::try_new(file, tile_index_schema(), Some(props)).at(path)?;
    writer.write(&batch).at(path)?;
    let file = writer.into_inner().at(path)?;
    Ok(file.sync_all().at(path)?)
}

fn column<'a, T: 'static>(batch: &'a RecordBatch, name: &str, path: &Path) -> Result<&'a T, TilesError> {
    batch
        .column_by_name(name)
        .and_then(|c| c.as_any().downcast_ref::<T>())
        .ok_or_else(|| TilesError::file(path, format!("column {name} is missing or has the wrong type")))
}

/// Reads a tile index back: its rows and its key-value metadata.
pub fn read_tile_index(path: &Path) -> Result<(Vec<TileRecord>, HashMap<String, String>), TilesError> {
    let file = std::fs::File::open(path).at(path)?;
    let builder = ParquetRecordBatchReaderBuilder::try_new(file).at(path)?;
    let metadata = builder
        .metadata()
        .file_metadata()
        .key_value_metadata()
        .map(|kv| {
            kv.iter()
                .map(|k| (k.key.clone(), k.value.clone().unwrap_or_default()))
                .collect()
        })
        .unwrap_or_default();
    let mut rows = Vec::new();
    for batch in builder.build().at(path)? {
        let b = batch.at(path)?;
        let ids = column::<StringArray>(&b, col::TILE_ID, path)?;
        let level = column::<UInt32Array>(&b, col::LEVEL, path)?;
        let h = column::<Float64Array>(&b, col::HEIGHT_M, path)?;
        let fp = column::<Float64Array>(&b, col::FOOTPRINT_M, path)?;
        let x = column::<Float64Array>(&b, col::X, path)?;
        let y = column::<Float64Array>(&b, col::Y, path)?;
        let epsg = column::<Int32Array>(&b, col::EPSG, path)?;
        let lon = column::<Float64Array>(&b, col::LON, path)?;
        let lat = column::<Float64Array>(&b, col::LAT, path)?;
        let source = column::<StringArray>(&b, col::SOURCE, path)?;
        let valid = column::<Float64Array>(&b, col::VALID_FRACTION, path)?;
        let rel = column::<StringArray>(&b, col::PATH, path)?;
        for i in 0..b.num_rows() {
            rows.push(TileRecord {
                tile_id: ids.value(i).to_string(),
                level: level.value(i),
                height_m: Metres(h.value(i)),
                footprint_m: Metres(fp.value(i)),
                x: Metres(x.value(i)),
                y: Metres(y.value(i)),
                epsg: Epsg(epsg.value(i) as u32),
                lon: Degrees(lon.value(i)),
                lat: Degrees(lat.value(i)),
                source: source.value(i).to_string(),
                valid_fraction: valid.value(i),
                path: rel.value(i).to_string(),
            });
        }
    }
    Ok((rows, metadata))
}
