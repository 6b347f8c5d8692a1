//! Shards: the Parquet files of a database. One schema per kind (place, height, and the compact index's
//! codebook and codes), defined once here;
//! descriptors as a typed FixedSizeList of f16 or f32 so any Parquet reader sees float vectors; GeoParquet
//! 1.1 metadata on place shards; provenance under `hevpr.*` keys; and a fast path that loads a descriptor
//! column straight from its pages into one contiguous matrix.

mod codes;
mod read;
mod write;

pub use codes::{
    codebook_schema, codes_metadata, codes_schema, footer_value, read_codebook, read_codes_shard, write_codebook,
    write_codes_shard, CodebookTables, CodesShard,
};

pub use read::{
    read_descriptors, read_descriptors_arrow, read_facts, read_height_levels, read_height_rows, read_place_rows,
    DescriptorMatrix, DescriptorRows, ShardFacts,
};
pub use write::{
    shard_metadata, write_descriptor_table, write_height_shard, write_place_shard, DescriptorColumn, HeightRecord,
    PlaceRecord, ShardInfo,
};

use arrow::datatypes::{DataType, Field, Schema, SchemaRef};
use std::sync::Arc;

/// Rows per row group and per shard file: whole-level reads stay sequential, memory per shard bounded.
pub const SHARD_ROWS: usize = 2048;

pub use crate::choice::DescriptorDtype;
pub use crate::names::{col, meta};

/// A shard problem, naming the file.
#[derive(Debug, thiserror::Error)]
pub enum ShardError {
    #[error(transparent)]
    File(#[from] crate::error::FileError),
}

fn descriptor_field(dtype: DescriptorDtype, dims: usize) -> Field {
    let item = match dtype {
        DescriptorDtype::F16 => DataType::Float16,
        DescriptorDtype::F32 => DataType::Float32,
    };
    Field::new(
        col::DESCRIPTOR,
        DataType::FixedSizeList(Arc::new(Field::new("item", item, false)), dims as i32),
        false,
    )
}

/// The place shard schema for a descriptor type and size.
pub fn place_schema(dtype: DescriptorDtype, dims: usize) -> SchemaRef {
    Arc::new(Schema::new(vec![
        Field::new(col::TILE_ID, DataType::Utf8, false),
        Field::new(col::LEVEL, DataType::UInt32, false),
        Field::new(col::HEIGHT_M, DataType::Float64, false),
        Field::new(col::FOOTPRINT_M, DataType::Float64, false),
        Field::new(col::X, DataType::Float64, false),
        Field::new(col::Y, DataType::Float64, false),
        Field::new(col::LON, DataType::Float64, false),
        Field::new(col::LAT, DataType::Float64, false),
        Field::new(col::GEOMETRY, DataType::Binary, false),
        Field::new(col::SOURCE, DataType::Utf8, false),
        Field::new(col::SOURCE_DATE, DataType::Utf8, true),
        Field::new(col::SOURCE_FINGERPRINT, DataType::Utf8, false),
        descriptor_field(dtype, dims),
    ]))
}

/// The height shard schema.
pub fn height_schema(dtype: DescriptorDtype, dims: usize) -> SchemaRef {
    Arc::new(Schema::new(vec![
        Field::new(col::SAMPLE_ID, DataType::Utf8, false),
        Field::new(col::LEVEL, DataType::UInt32, false),
        Field::new(col::HEIGHT_M, DataType::Float64, false),
        Field::new(col::FOOTPRINT_M, DataType::Float64, false),
        Field::new(col::X, DataType::Float64, false),
        Field::new(col::Y, DataType::Float64, false),
        Field::new(col::SOURCE, DataType::Utf8, false),
        Field::new(col::SOURCE_FINGERPRINT, DataType::Utf8, false),
        descriptor_field(dtype, dims),
    ]))
}

/// A square footprint as a WKB polygon (little endian, one closed ring, clockwise from north-west).
/// Written by hand: the five-point ring is all WKB needs, and no crate in the tree writes WKB.
///
/// # Units
/// Centre and side in metres of the shard's CRS.
pub fn square_wkb(cx: f64, cy: f64, side: f64) -> Vec<u8> {
    let h = side / 2.0;
    let ring = [
        (cx - h, cy + h),
        (cx + h, cy + h),
        (cx + h, cy - h),
        (cx - h, cy - h),
        (cx - h, cy + h),
    ];
    let mut b = Vec::with_capacity(9 + 4 + ring.len() * 16);
    b.push(1u8);
    b.extend(3u32.to_le_bytes());
    b.extend(1u32.to_le_bytes());
    b.extend((ring.len() as u32).to_le_bytes());
    for (x, y) in ring {
        b.extend(x.to_le_bytes());
        b.extend(y.to_le_bytes());
    }
    b
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn wkb_square() {
        let w = square_wkb(10.0, 20.0, 4.0);
        assert_eq!(w.len(), 1 + 4 + 4 + 4 + 5 * 16);
        assert_eq!(&w[..9], &[1, 3, 0, 0, 0, 1, 0, 0, 0]);
        assert_eq!(f64::from_le_bytes(w[13..21].try_into().unwrap()), 8.0);
        assert_eq!(f64::from_le_bytes(w[21..29].try_into().unwrap()), 22.0);
    }
}
