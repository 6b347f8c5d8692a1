//! Reading shards: scalar columns through arrow with a projection, and the descriptor column straight
//! from its pages. arrow-rs decodes `FixedSizeList<Float16>` at about 6 s per 100k x 8448 values
//! (measured when the shard layout was chosen); the shards hevpr writes hold that column as uncompressed PLAIN v2 pages,
//! whose value bytes are the little-endian floats themselves, so they are copied as they are. Files
//! laid out otherwise (rewritten by another tool) go through arrow's reader instead.

use super::{col, HeightRecord, PlaceRecord, ShardError};
use crate::error::{AtPath, FileProblem};
use crate::shards::DescriptorDtype;
use arrow::array::{Array, FixedSizeListArray, Float16Array, Float32Array, Float64Array, StringArray, UInt32Array};
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use parquet::arrow::ProjectionMask;
use parquet::basic::{Encoding, Type as PhysicalType};
use parquet::column::page::Page;
use parquet::file::reader::{FileReader, SerializedFileReader};
use std::path::{Path, PathBuf};

/// A shard's descriptors as one contiguous row-major matrix, in their stored type.
#[derive(Debug, Clone, PartialEq)]
pub enum DescriptorMatrix {
    F16 {
        rows: usize,
        dims: usize,
        values: Vec<half::f16>,
    },
    F32 {
        rows: usize,
        dims: usize,
        values: Vec<f32>,
    },
}

impl DescriptorMatrix {
    pub fn rows(&self) -> usize {
        match self {
            DescriptorMatrix::F16 { rows, .. } | DescriptorMatrix::F32 { rows, .. } => *rows,
        }
    }

    pub fn dims(&self) -> usize {
        match self {
            DescriptorMatrix::F16 { dims, .. } | DescriptorMatrix::F32 { dims, .. } => *dims,
        }
    }

    pub fn dtype(&self) -> DescriptorDtype {
        match self {
            DescriptorMatrix::F16 { .. } => DescriptorDtype::F16,
            DescriptorMatrix::F32 { .. } => DescriptorDtype::F32,
        }
    }

    /// Row `i` as f32.
    pub fn row_f32(&self, i: usize) -> Vec<f32> {
        match self {
            DescriptorMatrix::F16 { dims, values, .. } => {
                values[i * dims..(i + 1) * dims].iter().map(|v| v.to_f32()).collect()
            }
            DescriptorMatrix::F32 { dims, values, .. } => values[i * dims..(i + 1) * dims].to_vec(),
        }
    }
}

fn column<'a, T: 'static>(b: &'a arrow::array::RecordBatch, name: &str, path: &Path) -> Result<&'a T, ShardError> {
    b.column_by_name(name)
        .and_then(|c| c.as_any().downcast_ref::<T>())
        .ok_or_else(|| ShardError::file(path, format!("column {name} is missing or has the wrong type")))
}

/// Calls `each` on every record batch of the named columns of a shard.
fn for_each_batch(
    path: &Path,
    names: &[&str],
    mut each: impl FnMut(&arrow::array::RecordBatch) -> Result<(), ShardError>,
) -> Result<(), ShardError> {
    let file = std::fs::File::open(path).map_err(|e| ShardError::file(path, e))?;
    let builder = ParquetRecordBatchReaderBuilder::try_new(file).map_err(|e| ShardError::file(path, e))?;
    let mask = ProjectionMask::columns(builder.parquet_schema(), names.iter().copied());
    for batch in builder
        .with_projection(mask)
        .build()
        .map_err(|e| ShardError::file(path, e))?
    {
        each(&batch.map_err(|e| ShardError::file(path, e))?)?;
    }
    Ok(())
}

/// Reads every column of a place shard but the descriptor.
pub fn read_place_rows(path: &Path) -> Result<Vec<PlaceRecord>, ShardError> {
    let names = [
        col::TILE_ID,
        col::LEVEL,
        col::HEIGHT_M,
        col::FOOTPRINT_M,
        col::X,
        col::Y,
        col::LON,
        col::LAT,
        col::SOURCE,
        col::SOURCE_DATE,
        col::SOURCE_FINGERPRINT,
    ];
    let mut out = Vec::new();
    for_each_batch(path, &names, |b| {
        let s = |n| column::<StringArray>(b, n, path);
        let f = |n| column::<Float64Array>(b, n, path);
        let (ids, src, date, fp) = (
            s(col::TILE_ID)?,
            s(col::SOURCE)?,
            s(col::SOURCE_DATE)?,
            s(col::SOURCE_FINGERPRINT)?,
        );
        let level = column::<UInt32Array>(b, col::LEVEL, path)?;
        let (h, fpm, x, y, lon, lat) = (
            f(col::HEIGHT_M)?,
            f(col::FOOTPRINT_M)?,
            f(col::X)?,
            f(col::Y)?,
            f(col::LON)?,
            f(col::LAT)?,
        );
        for i in 0..b.num_rows() {
            out.push(PlaceRecord {
                tile_id: ids.value(i).into(),
                level: level.value(i),
                height_m: h.value(i),
                footprint_m: fpm.value(i),
                x: x.value(i),
                y: y.value(i),
                lon: lon.value(i),
                lat: lat.value(i),
                source: src.value(i).into(),
                source_date: (!date.is_null(i)).then(|| date.value(i).to_string()),
                source_fingerprint: fp.value(i).into(),
            });
        }
        Ok(())
    })?;
    Ok(out)
}

/// The rows of a height shard, without descriptors.
pub fn read_height_rows(path: &Path) -> Result<Vec<HeightRecord>, ShardError> {
    let names = [
        col::SAMPLE_ID,
        col::LEVEL,
        col::HEIGHT_M,
        col::FOOTPRINT_M,
        col::X,
        col::Y,
        col::SOURCE,
        col::SOURCE_FINGERPRINT,
    ];
    let mut out = Vec::new();
    for_each_batch(path, &names, |b| {
        let s = |n| column::<StringArray>(b, n, path);
        let f = |n| column::<Float64Array>(b, n, path);
        let (ids, src, fp) = (s(col::SAMPLE_ID)?, s(col::SOURCE)?, s(col::SOURCE_FINGERPRINT)?);
        let level = column::<UInt32Array>(b, col::LEVEL, path)?;
        let (h, fpm, x, y) = (f(col::HEIGHT_M)?, f(col::FOOTPRINT_M)?, f(col::X)?, f(col::Y)?);
        for i in 0..b.num_rows() {
            out.push(HeightRecord {
                sample_id: ids.value(i).into(),
                level: level.value(i),
                height_m: h.value(i),
                footprint_m: fpm.value(i),
                x: x.value(i),
                y: y.value(i),
                source: src.value(i).into(),
                source_fingerprint: fp.value(i).into(),
            });
        }
        Ok(())
    })?;
    Ok(out)
}

/// The level index of every row of a height shard.
pub fn read_height_levels(path: &Path) -> Result<Vec<usize>, ShardError> {
    let mut out = Vec::new();
    for_each_batch(path, &[col::LEVEL], |b| {
        out.extend(
            column::<UInt32Array>(b, col::LEVEL, path)?
                .values()
                .iter()
                .map(|&l| l as usize),
        );
        Ok(())
    })?;
    Ok(out)
}

/// Reads the descriptor column of a place or height shard into one matrix.
pub fn read_descriptors(path: &Path) -> Result<DescriptorMatrix, ShardError> {
    match read_pages(path)? {
        Some(m) => Ok(m),
        None => read_descriptors_arrow(path),
    }
}

/// The page-copy path; `None` when the file is not laid out as hevpr writes it.
fn read_pages(path: &Path) -> Result<Option<DescriptorMatrix>, ShardError> {
    let file = std::fs::File::open(path).map_err(|e| ShardError::file(path, e))?;
    let reader = SerializedFileReader::new(file).map_err(|e| ShardError::file(path, e))?;
    let meta = reader.metadata();
    let schema = meta.file_metadata().schema_descr();
    let Some(ci) = (0..schema.num_columns())
        .find(|&i| schema.column(i).path().parts().first().map(String::as_str) == Some(col::DESCRIPTOR))
    else {
        return Err(ShardError::file(path, format!("has no {} column", col::DESCRIPTOR)));
    };
    let descr = schema.column(ci);
    let dtype = match (descr.physical_type(), descr.type_length()) {
        (PhysicalType::FLOAT, _) => DescriptorDtype::F32,
        (PhysicalType::FIXED_LEN_BYTE_ARRAY, 2) => DescriptorDtype::F16,
        _ => return Err(ShardError::file(path, "descriptor values are neither f32 nor f16")),
    };
    let rows = meta.file_metadata().num_rows() as usize;
    let width = dtype.bytes() as usize;
    let mut bytes: Vec<u8> = Vec::new();
    for rg in 0..reader.num_row_groups() {
        let group = reader.get_row_group(rg).map_err(|e| ShardError::file(path, e))?;
        let mut pages = group
            .get_column_page_reader(ci)
            .map_err(|e| ShardError::file(path, e))?;
        while let Some(page) = pages.get_next_page().map_err(|e| ShardError::file(path, e))? {
            match page {
                // The page reader has already decompressed a v2 page's values; its levels never are.
                Page::DataPageV2 {
                    buf,
                    encoding: Encoding::PLAIN,
                    num_nulls: 0,
                    def_levels_byte_len,
                    rep_levels_byte_len,
                    ..
                } => {
                    bytes.extend_from_slice(&buf[(def_levels_byte_len + rep_levels_byte_len) as usize..]);
                }
                _ => return Ok(None),
            }
        }
    }
    if rows == 0 || !bytes.len().is_multiple_of(rows * width) {
        return Ok(None);
    }
    let dims = bytes.len() / width / rows;
    Ok(Some(matrix_of_bytes(dtype, rows, dims, &bytes)))
}

/// Little-endian stored floats as a matrix of `rows` x `dims`.
fn matrix_of_bytes(dtype: DescriptorDtype, rows: usize, dims: usize, bytes: &[u8]) -> DescriptorMatrix {
    match dtype {
        DescriptorDtype::F16 => DescriptorMatrix::F16 {
            rows,
            dims,
            values: bytes
                .chunks_exact(2)
                .map(|c| half::f16::from_le_bytes([c[0], c[1]]))
                .collect(),
        },
        DescriptorDtype::F32 => DescriptorMatrix::F32 {
            rows,
            dims,
            values: bytes
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                .collect(),
        },
    }
}

/// Random access to the descriptor rows of a place or height shard, for re-ranking a short list. In the
/// layout hevpr writes (uncompressed PLAIN pages without nulls, one fixed-size list per row) a page's
/// values are its last bytes, so each row is one positioned read found from the footer's offset index;
/// the footer is parsed once, when opened. Files laid out otherwise are read through arrow with a row
/// selection, which decodes every page that holds a wanted row.
#[derive(Debug)]
pub struct DescriptorRows {
    path: PathBuf,
    rows: usize,
    layout: Option<RowLayout>,
}

/// Where each row's values lie in a shard hevpr wrote.
#[derive(Debug)]
struct RowLayout {
    dtype: DescriptorDtype,
    dims: usize,
    /// Of each data page, in row order: its first row (in the file) and the file offset of that row's
    /// first value byte.
    pages: Vec<(usize, u64)>,
}

impl DescriptorRows {
    /// Reads the footer of `path` and its offset index.
    pub fn open(path: &Path) -> Result<DescriptorRows, ShardError> {
        use parquet::file::metadata::{PageIndexPolicy, ParquetMetaDataReader};
        let file = std::fs::File::open(path).map_err(|e| ShardError::file(path, e))?;
        let meta = ParquetMetaDataReader::new()
            .with_offset_index_policy(PageIndexPolicy::Optional)
            .parse_and_finish(&file)
            .map_err(|e| ShardError::file(path, e))?;
        let rows = meta.file_metadata().num_rows() as usize;
        Ok(DescriptorRows {
            path: path.to_path_buf(),
            rows,
            layout: row_layout(&meta, rows),
        })
    }

    /// Rows the shard holds.
    pub fn rows(&self) -> usize {
        self.rows
    }

    /// Whether rows are read by position (hevpr's own layout) rather than decoded through arrow.
    pub fn positioned(&self) -> bool {
        self.layout.is_some()
    }

    /// The descriptors of `rows` (ascending, distinct), in that order.
    pub fn read(&self, rows: &[usize]) -> Result<DescriptorMatrix, ShardError> {
        let path = self.path.as_path();
        if rows.windows(2).any(|w| w[0] >= w[1]) {
            return Err(ShardError::file(path, "rows to read must be ascending and distinct"));
        }
        if let Some(&bad) = rows.iter().find(|&&r| r >= self.rows) {
            return Err(ShardError::file(
                path,
                format!("has {} rows; row {bad} was asked for", self.rows),
            ));
        }
        let Some(layout) = &self.layout else {
            return read_rows_arrow(path, rows, self.rows);
        };
        use std::os::unix::fs::FileExt;
        let file = std::fs::File::open(path).map_err(|e| ShardError::file(path, e))?;
        let width = layout.dtype.bytes() as usize;
        let row_bytes = layout.dims * width;
        let mut bytes = vec![0u8; rows.len() * row_bytes];
        for (k, &r) in rows.iter().enumerate() {
            let page = layout.pages.partition_point(|&(first, _)| first <= r) - 1;
            let (first, start) = layout.pages[page];
            let at = start + ((r - first) * row_bytes) as u64;
            file.read_exact_at(&mut bytes[k * row_bytes..(k + 1) * row_bytes], at)
                .map_err(|e| ShardError::file(path, format!("row {r}: {e}")))?;
        }
        Ok(matrix_of_bytes(layout.dtype, rows.len(), layout.dims, &bytes))
    }
}

/// The positions of a shard's rows, when its descriptor column is laid out as hevpr writes it: a
/// required fixed-size list of required floats, every row full, uncompressed, without a dictionary,
/// PLAIN values, and an offset index whose every page is large enough for its rows' values.
fn row_layout(meta: &parquet::file::metadata::ParquetMetaData, rows: usize) -> Option<RowLayout> {
    use parquet::basic::Compression;
    let schema = meta.file_metadata().schema_descr();
    let ci = (0..schema.num_columns())
        .find(|&i| schema.column(i).path().parts().first().map(String::as_str) == Some(col::DESCRIPTOR))?;
    let descr = schema.column(ci);
    let dtype = match (descr.physical_type(), descr.type_length()) {
        (PhysicalType::FLOAT, _) => DescriptorDtype::F32,
        (PhysicalType::FIXED_LEN_BYTE_ARRAY, 2) => DescriptorDtype::F16,
        _ => return None,
    };
    // One repeated level and no optional one: a null list or item cannot be stored.
    if rows == 0 || descr.max_rep_level() != 1 || descr.max_def_level() != 1 {
        return None;
    }
    let width = dtype.bytes() as usize;
    let mut dims = None;
    let mut pages = Vec::new();
    let mut first_of_group = 0usize;
    for (rg, group) in meta.row_groups().iter().enumerate() {
        let chunk = group.column(ci);
        let group_rows = group.num_rows() as usize;
        let plain = chunk.encodings().all(|e| matches!(e, Encoding::PLAIN | Encoding::RLE));
        if chunk.compression() != Compression::UNCOMPRESSED || chunk.dictionary_page_offset().is_some() || !plain {
            return None;
        }
        if group_rows == 0 || !(chunk.num_values() as usize).is_multiple_of(group_rows) {
            return None;
        }
        let d = chunk.num_values() as usize / group_rows;
        if *dims.get_or_insert(d) != d || d == 0 {
            return None;
        }
        let locations = meta.page_index_for_row_group(rg).page_locations(ci)?.clone();
        for (p, loc) in locations.iter().enumerate() {
            let first = loc.first_row_index as usize;
            let next = locations.get(p + 1).map_or(group_rows, |n| n.first_row_index as usize);
            if next <= first || next > group_rows {
                return None;
            }
            let values = ((next - first) * d * width) as u64;
            let end = loc.offset as u64 + loc.compressed_page_size as u64;
            if (loc.compressed_page_size as u64) <= values {
                return None;
            }
            pages.push((first_of_group + first, end - values));
        }
        if locations.first()?.first_row_index != 0 {
            return None;
        }
        first_of_group += group_rows;
    }
    let dims = dims?;
    (first_of_group == rows).then_some(RowLayout { dtype, dims, pages })
}

/// Rows `rows` (ascending, distinct, below `total`) through arrow with a row selection: only the
/// pages that hold them are decoded, by the file's page index where it has one.
fn read_rows_arrow(path: &Path, rows: &[usize], total: usize) -> Result<DescriptorMatrix, ShardError> {
    use parquet::arrow::arrow_reader::{ArrowReaderOptions, RowSelection, RowSelector};
    let file = std::fs::File::open(path).map_err(|e| ShardError::file(path, e))?;
    let options =
        ArrowReaderOptions::new().with_offset_index_policy(parquet::file::metadata::PageIndexPolicy::Optional);
    let builder =
        ParquetRecordBatchReaderBuilder::try_new_with_options(file, options).map_err(|e| ShardError::file(path, e))?;
    let mut selectors = Vec::new();
    let mut at = 0;
    for &r in rows {
        if r > at {
            selectors.push(RowSelector::skip(r - at));
        }
        selectors.push(RowSelector::select(1));
        at = r + 1;
    }
    if total > at {
        selectors.push(RowSelector::skip(total - at));
    }
    let mask = ProjectionMask::columns(builder.parquet_schema(), [col::DESCRIPTOR]);
    let reader = builder
        .with_projection(mask)
        .with_row_selection(RowSelection::from(selectors))
        .build()
        .map_err(|e| ShardError::file(path, e))?;
    collect_descriptors(path, reader)
}

/// Reads the descriptor column through arrow's list decoding: the general path for any writer's files.
pub fn read_descriptors_arrow(path: &Path) -> Result<DescriptorMatrix, ShardError> {
    let file = std::fs::File::open(path).map_err(|e| ShardError::file(path, e))?;
    let builder = ParquetRecordBatchReaderBuilder::try_new(file).map_err(|e| ShardError::file(path, e))?;
    let mask = ProjectionMask::columns(builder.parquet_schema(), [col::DESCRIPTOR]);
    let reader = builder
        .with_projection(mask)
        .build()
        .map_err(|e| ShardError::file(path, e))?;
    collect_descriptors(path, reader)
}

/// The descriptor column of every batch `reader` gives, as one matrix.
fn collect_descriptors(
    path: &Path,
    reader: parquet::arrow::arrow_reader::ParquetRecordBatchReader,
) -> Result<DescriptorMatrix, ShardError> {
    let (mut f16s, mut f32s, mut rows, mut dims) = (Vec::new(), Vec::new(), 0, 0);
    for batch in reader {
        let b = batch.map_err(|e| ShardError::file(path, e))?;
        let list = column::<FixedSizeListArray>(&b, col::DESCRIPTOR, path)?;
        dims = list.value_length() as usize;
        rows += list.len();
        let values = list.values();
        if let Some(v) = values.as_any().downcast_ref::<Float16Array>() {
            f16s.extend_from_slice(v.values());
        } else if let Some(v) = values.as_any().downcast_ref::<Float32Array>() {
            f32s.extend_from_slice(v.values());
        } else {
            return Err(ShardError::file(path, "descriptor values are neither f32 nor f16"));
        }
    }
    Ok(if f32s.is_empty() && !f16s.is_empty() {
        DescriptorMatrix::F16 {
            rows,
            dims,
            values: f16s,
        }
    } else {
        DescriptorMatrix::F32 {
            rows,
            dims,
            values: f32s,
        }
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::shards::{shard_metadata, write_height_shard};

    #[test]
    fn rows_are_read_by_position_across_pages_and_other_layouts_through_arrow() {
        let dir = tempfile::tempdir().unwrap();
        let (n, dims) = (700, 2048);
        let rows: Vec<HeightRecord> = (0..n)
            .map(|i| HeightRecord {
                sample_id: format!("s{i}"),
                level: 0,
                height_m: 1.0,
                footprint_m: 1.0,
                x: 0.0,
                y: 0.0,
                source: "s".into(),
                source_fingerprint: format!("{i:032x}"),
            })
            .collect();
        let desc: Vec<f32> = (0..n * dims).map(|i| ((i * 7919) % 1013) as f32 - 500.0).collect();
        for dtype in [DescriptorDtype::F16, DescriptorDtype::F32] {
            let info = write_height_shard(
                dir.path(),
                &format!("{dtype:?}"),
                &rows,
                &desc,
                dims,
                dtype,
                shard_metadata("height", "{}", 1, dims),
            )
            .unwrap();
            let path = dir.path().join(info.path);
            let reader = DescriptorRows::open(&path).unwrap();
            assert!(reader.positioned());
            let pages = &reader.layout.as_ref().unwrap().pages;
            assert!(pages.len() > 2, "the rows span several pages");
            // Each page's first and last rows, and one inside.
            let mut want: Vec<usize> = pages
                .iter()
                .flat_map(|&(first, _)| [first.saturating_sub(1), first, first + 3])
                .chain([n - 1])
                .collect();
            want.sort_unstable();
            want.dedup();
            let got = reader.read(&want).unwrap();
            assert_eq!(got, read_rows_arrow(&path, &want, n).unwrap());
            for (k, &r) in want.iter().enumerate() {
                assert_eq!(got.row_f32(k), desc[r * dims..(r + 1) * dims], "row {r}");
            }
            // The same table re-written compressed, as another tool might: decoded through arrow.
            let file = std::fs::File::open(&path).unwrap();
            let batches: Vec<_> = ParquetRecordBatchReaderBuilder::try_new(file)
                .unwrap()
                .build()
                .unwrap()
                .map(Result::unwrap)
                .collect();
            let other = dir.path().join(format!("other-{dtype:?}.parquet"));
            let props = parquet::file::properties::WriterProperties::builder()
                .set_compression(parquet::basic::Compression::SNAPPY)
                .build();
            let mut w = parquet::arrow::ArrowWriter::try_new(
                std::fs::File::create(&other).unwrap(),
                batches[0].schema(),
                Some(props),
            )
            .unwrap();
            for b in &batches {
                w.write(b).unwrap();
            }
            w.close().unwrap();
            let foreign = DescriptorRows::open(&other).unwrap();
            assert!(!foreign.positioned());
            assert_eq!(foreign.read(&want).unwrap(), got);
        }
    }

    #[test]
    fn hevpr_files_take_the_page_copy_path_and_agree_with_arrow() {
        let dir = tempfile::tempdir().unwrap();
        let rows: Vec<HeightRecord> = (0..300)
            .map(|i| HeightRecord {
                sample_id: format!("s{i}"),
                level: 0,
                height_m: 1.0,
                footprint_m: 1.0,
                x: 0.0,
                y: 0.0,
                source: "s".into(),
                source_fingerprint: format!("{i:032x}"),
            })
            .collect();
        let desc: Vec<f32> = (0..300 * 128)
            .map(|i| ((i * 7919) % 1000) as f32 / 1000.0 - 0.5)
            .collect();
        for dtype in [DescriptorDtype::F16, DescriptorDtype::F32] {
            let info = write_height_shard(
                dir.path(),
                &format!("{dtype:?}"),
                &rows,
                &desc,
                128,
                dtype,
                shard_metadata("height", "{}", 1, 128),
            )
            .unwrap();
            let path = dir.path().join(info.path);
            let fast = read_pages(&path).unwrap().expect("hevpr's own layout is page-copied");
            assert_eq!(fast, read_descriptors_arrow(&path).unwrap());
            assert_eq!((fast.rows(), fast.dims(), fast.dtype()), (300, 128, dtype));
            assert_eq!(read_height_rows(&path).unwrap(), rows);
            let tol = if dtype == DescriptorDtype::F16 { 1e-3 } else { 0.0 };
            assert!(fast
                .row_f32(17)
                .iter()
                .zip(&desc[17 * 128..18 * 128])
                .all(|(a, b)| (a - b).abs() <= tol));
        }
    }
}

/// What a shard's footer says of it: row count and the `hevpr.*` provenance keys.
#[derive(Debug, Clone, PartialEq)]
pub struct ShardFacts {
    pub rows: usize,
    /// `place` or `height`.
    pub kind: Option<String>,
    /// Descriptor dimensions.
    pub dims: Option<usize>,
    /// The `weights_sha256` of the encoder identity.
    pub weights_sha256: Option<String>,
}

/// Reads only the footer of a shard: cheap enough to run each time a shard is opened.
pub fn read_facts(path: &Path) -> Result<ShardFacts, ShardError> {
    let file = std::fs::File::open(path).at(path)?;
    let reader =
        SerializedFileReader::new(file).map_err(|e| ShardError::file(path, format!("not a Parquet file: {e}")))?;
    let meta = reader.metadata().file_metadata();
    let kv = |key: &str| {
        meta.key_value_metadata()?
            .iter()
            .find(|k| k.key == key)
            .and_then(|k| k.value.clone())
    };
    let weights_sha256 = kv(super::meta::ENCODER).and_then(|j| {
        let v: serde_json::Value = serde_json::from_str(&j).ok()?;
        v.get("weights_sha256")?.as_str().map(String::from)
    });
    Ok(ShardFacts {
        rows: usize::try_from(meta.num_rows()).unwrap_or(0),
        kind: kv(super::meta::KIND),
        dims: kv(super::meta::DIMS).and_then(|d| d.parse().ok()),
        weights_sha256,
    })
}
