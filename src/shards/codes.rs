//! The compact index's files: a codebook (every centroid of the product quantiser's subspaces and of
//! the coarse quantiser, one row each) and codes shards, one per place shard and in its row order (tile
//! id, inverted list, code bytes), each naming the codebook it was encoded with and the place shard it
//! encodes. Written aside and renamed, under content-addressed names, as every shard.

use super::{col, meta, ShardError};
use crate::error::{AtPath, FileProblem};
use crate::quantise::{CoarseQuantiser, Codebooks, IndexKind, ProductQuantiser};
use arrow::array::{Array, FixedSizeBinaryArray, Float32Array, ListArray, RecordBatch, StringArray, UInt32Array};
use arrow::datatypes::{DataType, Field, Schema, SchemaRef};
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use std::path::Path;
use std::sync::Arc;

/// The codebook part of the product quantiser's centroids, and of the coarse quantiser's.
pub const PART_PQ: &str = "pq";
pub const PART_COARSE: &str = "coarse";

/// The codebook schema.
pub fn codebook_schema() -> SchemaRef {
    Arc::new(Schema::new(vec![
        Field::new(col::PART, DataType::Utf8, false),
        Field::new(col::SUBSPACE, DataType::UInt32, false),
        Field::new(col::CENTROID, DataType::UInt32, false),
        Field::new(
            col::VALUES,
            DataType::List(Arc::new(Field::new("item", DataType::Float32, false))),
            false,
        ),
    ]))
}

/// The codes shard schema for `bytes` code bytes per tile.
pub fn codes_schema(bytes: usize) -> SchemaRef {
    Arc::new(Schema::new(vec![
        Field::new(col::TILE_ID, DataType::Utf8, false),
        Field::new(col::LIST, DataType::UInt32, false),
        Field::new(col::CODE, DataType::FixedSizeBinary(bytes as i32), false),
    ]))
}

/// Codebook centroids as stored: the product quantiser's (`subspaces` x 256 x `sub_dims`) and the
/// coarse quantiser's (`lists` x dims, empty without inverted lists).
#[derive(Debug, Clone, PartialEq)]
pub struct CodebookTables {
    pub subspaces: usize,
    pub sub_dims: usize,
    pub pq: Vec<f32>,
    pub lists: usize,
    pub coarse: Vec<f32>,
}

impl CodebookTables {
    /// The tables of trained codebooks.
    pub fn of(b: &Codebooks) -> CodebookTables {
        CodebookTables {
            subspaces: b.pq.subspaces,
            sub_dims: b.pq.sub_dims(),
            pq: b.pq.centroids.clone(),
            lists: b.coarse.as_ref().map_or(0, |c| c.lists),
            coarse: b.coarse.as_ref().map_or_else(Vec::new, |c| c.centroids.clone()),
        }
    }

    /// The codebooks of `kind` these tables hold.
    pub fn into_codebooks(self, kind: IndexKind) -> Codebooks {
        let dims = self.subspaces * self.sub_dims;
        Codebooks {
            kind,
            pq: ProductQuantiser {
                dims,
                subspaces: self.subspaces,
                centroids: self.pq,
            },
            coarse: (self.lists > 0).then_some(CoarseQuantiser {
                dims,
                lists: self.lists,
                centroids: self.coarse,
            }),
        }
    }
}

/// Writes a codebook into `dir` as `<stem>-<sha256 prefix>.parquet`.
pub fn write_codebook(
    dir: &Path,
    stem: &str,
    t: &CodebookTables,
    kv: Vec<(String, String)>,
) -> Result<super::ShardInfo, ShardError> {
    let path = &dir.join(stem);
    let (mut parts, mut subs, mut cents, mut offsets) = (Vec::new(), Vec::new(), Vec::new(), vec![0i32]);
    let mut values: Vec<f32> = Vec::with_capacity(t.pq.len() + t.coarse.len());
    let centroids = t.pq.len().checked_div(t.sub_dims).unwrap_or(0);
    for (i, c) in t.pq.chunks_exact(t.sub_dims.max(1)).take(centroids).enumerate() {
        parts.push(PART_PQ);
        subs.push((i / crate::quantise::CENTROIDS) as u32);
        cents.push((i % crate::quantise::CENTROIDS) as u32);
        values.extend_from_slice(c);
        offsets.push(values.len() as i32);
    }
    if let Some(width) = t.coarse.len().checked_div(t.lists) {
        for (i, c) in t.coarse.chunks_exact(width.max(1)).enumerate() {
            parts.push(PART_COARSE);
            subs.push(0);
            cents.push(i as u32);
            values.extend_from_slice(c);
            offsets.push(values.len() as i32);
        }
    }
    let item = Arc::new(Field::new("item", DataType::Float32, false));
    let list = ListArray::try_new(
        item,
        arrow::buffer::OffsetBuffer::new(offsets.into()),
        Arc::new(Float32Array::from(values)),
        None,
    )
    .at(path)?;
    let schema = codebook_schema();
    let batch = RecordBatch::try_new(
        schema.clone(),
        vec![
            Arc::new(StringArray::from(parts)),
            Arc::new(UInt32Array::from(subs)),
            Arc::new(UInt32Array::from(cents)),
            Arc::new(list),
        ],
    )
    .at(path)?;
    super::write::write_file(dir, stem, schema, batch, kv)
}

/// Reads a codebook, checking that its rows make whole, equal-sized tables.
pub fn read_codebook(path: &Path) -> Result<CodebookTables, ShardError> {
    let file = std::fs::File::open(path).at(path)?;
    let builder = ParquetRecordBatchReaderBuilder::try_new(file).map_err(|e| ShardError::file(path, e))?;
    let (mut pq, mut coarse) = (Vec::new(), Vec::new());
    let (mut sub_dims, mut dims, mut subspaces, mut lists) = (None, None, 0usize, 0usize);
    for batch in builder.build().map_err(|e| ShardError::file(path, e))? {
        let b = batch.map_err(|e| ShardError::file(path, e))?;
        let get = |name: &str| {
            b.column_by_name(name)
                .ok_or_else(|| ShardError::file(path, format!("has no {name} column: not a codebook")))
        };
        let part = get(col::PART)?.as_any().downcast_ref::<StringArray>();
        let sub = get(col::SUBSPACE)?.as_any().downcast_ref::<UInt32Array>();
        let cent = get(col::CENTROID)?.as_any().downcast_ref::<UInt32Array>();
        let vals = get(col::VALUES)?.as_any().downcast_ref::<ListArray>();
        let (Some(part), Some(sub), Some(cent), Some(vals)) = (part, sub, cent, vals) else {
            return Err(ShardError::file(path, "a codebook column has the wrong type"));
        };
        for i in 0..b.num_rows() {
            let v = vals.value(i);
            let v = v
                .as_any()
                .downcast_ref::<Float32Array>()
                .ok_or_else(|| ShardError::file(path, format!("{}: values are not f32", col::VALUES)))?;
            let (width, store) = match part.value(i) {
                PART_PQ => {
                    let at = sub.value(i) as usize * crate::quantise::CENTROIDS + cent.value(i) as usize;
                    // Rows are stored in order, subspace by subspace: anything else is not hevpr's.
                    if cent.value(i) as usize >= crate::quantise::CENTROIDS || at != pq.len() / v.len().max(1) {
                        return Err(ShardError::file(
                            path,
                            format!(
                                "row {i}: pq subspace {} centroid {} is out of order",
                                sub.value(i),
                                cent.value(i)
                            ),
                        ));
                    }
                    subspaces = sub.value(i) as usize + 1;
                    (&mut sub_dims, &mut pq)
                }
                PART_COARSE => {
                    if cent.value(i) as usize != lists {
                        return Err(ShardError::file(
                            path,
                            format!("row {i}: coarse centroid {} is out of order", cent.value(i)),
                        ));
                    }
                    lists += 1;
                    (&mut dims, &mut coarse)
                }
                other => {
                    return Err(ShardError::file(
                        path,
                        format!("row {i}: part {other:?} is not pq or coarse"),
                    ))
                }
            };
            if *width.get_or_insert(v.len()) != v.len() || v.is_empty() {
                return Err(ShardError::file(
                    path,
                    format!("row {i}: {} values, unlike the rows before", v.len()),
                ));
            }
            store.extend_from_slice(v.values());
        }
    }
    let sub_dims = sub_dims.unwrap_or(0);
    if sub_dims == 0 || pq.len() != subspaces * crate::quantise::CENTROIDS * sub_dims {
        return Err(ShardError::file(
            path,
            format!(
                "holds {} pq centroids, not 256 for each of {subspaces} subspaces",
                pq.len() / sub_dims.max(1)
            ),
        ));
    }
    if dims.is_some_and(|d| d != subspaces * sub_dims) {
        return Err(ShardError::file(
            path,
            format!(
                "coarse centroids have {} values, the subspaces {}",
                dims.unwrap_or(0),
                subspaces * sub_dims
            ),
        ));
    }
    Ok(CodebookTables {
        subspaces,
        sub_dims,
        pq,
        lists,
        coarse,
    })
}

/// One codes shard in memory.
#[derive(Debug, Clone, PartialEq)]
pub struct CodesShard {
    pub tile_ids: Vec<String>,
    pub lists: Vec<u32>,
    /// Row-major, `bytes_per_tile` each.
    pub codes: Vec<u8>,
    pub bytes_per_tile: usize,
}

/// Writes a codes shard into `dir`.
pub fn write_codes_shard(
    dir: &Path,
    stem: &str,
    tile_ids: &[&str],
    lists: &[u32],
    codes: &[u8],
    bytes_per_tile: usize,
    kv: Vec<(String, String)>,
) -> Result<super::ShardInfo, ShardError> {
    let path = &dir.join(stem);
    let schema = codes_schema(bytes_per_tile);
    let code_col = FixedSizeBinaryArray::try_new(bytes_per_tile as i32, codes.to_vec().into(), None).at(path)?;
    let batch = RecordBatch::try_new(
        schema.clone(),
        vec![
            Arc::new(StringArray::from_iter_values(tile_ids.iter().copied())),
            Arc::new(UInt32Array::from(lists.to_vec())),
            Arc::new(code_col),
        ],
    )
    .at(path)?;
    super::write::write_file(dir, stem, schema, batch, kv)
}

/// Reads a codes shard.
pub fn read_codes_shard(path: &Path) -> Result<CodesShard, ShardError> {
    let file = std::fs::File::open(path).at(path)?;
    let builder = ParquetRecordBatchReaderBuilder::try_new(file).map_err(|e| ShardError::file(path, e))?;
    let mut out = CodesShard {
        tile_ids: Vec::new(),
        lists: Vec::new(),
        codes: Vec::new(),
        bytes_per_tile: 0,
    };
    for batch in builder.build().map_err(|e| ShardError::file(path, e))? {
        let b = batch.map_err(|e| ShardError::file(path, e))?;
        let ids = b
            .column_by_name(col::TILE_ID)
            .and_then(|c| c.as_any().downcast_ref::<StringArray>());
        let lists = b
            .column_by_name(col::LIST)
            .and_then(|c| c.as_any().downcast_ref::<UInt32Array>());
        let codes = b
            .column_by_name(col::CODE)
            .and_then(|c| c.as_any().downcast_ref::<FixedSizeBinaryArray>());
        let (Some(ids), Some(lists), Some(codes)) = (ids, lists, codes) else {
            return Err(ShardError::file(
                path,
                "columns tile_id, list and code are missing or of the wrong type: not a codes shard",
            ));
        };
        out.bytes_per_tile = codes.value_length() as usize;
        for i in 0..b.num_rows() {
            out.tile_ids.push(ids.value(i).to_string());
            out.lists.push(lists.value(i));
            out.codes.extend_from_slice(codes.value(i));
        }
    }
    Ok(out)
}

/// The metadata of a codes shard: what it is, the codebook it was encoded with, the place shard it
/// encodes.
pub fn codes_metadata(codebook_sha256: &str, place_shard: &str) -> Vec<(String, String)> {
    vec![
        (meta::KIND.into(), "codes".into()),
        (meta::CODEBOOK.into(), codebook_sha256.into()),
        (meta::PLACE_SHARD.into(), place_shard.into()),
        (meta::VERSION.into(), env!("CARGO_PKG_VERSION").into()),
    ]
}

/// A key of a file's footer metadata.
pub fn footer_value(path: &Path, key: &str) -> Result<Option<String>, ShardError> {
    use parquet::file::reader::{FileReader, SerializedFileReader};
    let file = std::fs::File::open(path).at(path)?;
    let reader =
        SerializedFileReader::new(file).map_err(|e| ShardError::file(path, format!("not a Parquet file: {e}")))?;
    Ok(reader
        .metadata()
        .file_metadata()
        .key_value_metadata()
        .and_then(|kv| kv.iter().find(|k| k.key == key).and_then(|k| k.value.clone())))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::quantise::{IndexSpec, CENTROIDS};
    use rand::{Rng, SeedableRng};

    #[test]
    fn codebooks_and_codes_round_trip_and_odd_files_are_refused() {
        let tmp = tempfile::tempdir().unwrap();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        let dims = 12;
        let rows: Vec<f32> = (0..400 * dims).map(|_| rng.random_range(-1.0..1.0)).collect();
        let spec = IndexSpec {
            kind: IndexKind::IvfPq,
            bytes_per_tile: 4,
            lists: 3,
            seed: 2,
        };
        let books = Codebooks::train(&rows, dims, spec).unwrap();
        let info = write_codebook(tmp.path(), "codebook", &CodebookTables::of(&books), vec![]).unwrap();
        let back = read_codebook(&tmp.path().join(&info.path)).unwrap();
        assert_eq!(back.clone().into_codebooks(IndexKind::IvfPq), books);
        assert_eq!(back.pq.len(), 4 * CENTROIDS * 3);

        let (lists, codes) = books.encode(&rows[..5 * dims]);
        let ids = ["a", "b", "c", "d", "e"];
        let kv = codes_metadata("ab", "place/x.parquet");
        let c = write_codes_shard(tmp.path(), "codes", &ids, &lists, &codes, 4, kv).unwrap();
        let path = tmp.path().join(&c.path);
        let got = read_codes_shard(&path).unwrap();
        assert_eq!((got.lists, got.codes, got.bytes_per_tile), (lists, codes, 4));
        assert_eq!(got.tile_ids, ids);
        assert_eq!(footer_value(&path, meta::CODEBOOK).unwrap().as_deref(), Some("ab"));
        // A codes shard is not a codebook.
        let e = read_codebook(&path).unwrap_err().to_string();
        assert!(e.contains("has no part column"), "{e}");
    }

    #[test]
    fn short_lists_read_only_their_rows() {
        let tmp = tempfile::tempdir().unwrap();
        let dims = 6;
        let n = 300;
        let values: Vec<f32> = (0..n * dims).map(|i| i as f32 / 1000.0).collect();
        let rows: Vec<crate::shards::PlaceRecord> = (0..n)
            .map(|i| crate::shards::PlaceRecord {
                tile_id: format!("t{i}"),
                level: 0,
                height_m: 100.0,
                footprint_m: 10.0,
                x: i as f64,
                y: 0.0,
                lon: 0.0,
                lat: 0.0,
                source: "s".into(),
                source_date: None,
                source_fingerprint: "f".into(),
            })
            .collect();
        let projjson = r#"{"type":"ProjectedCRS","name":"x"}"#;
        let info = crate::shards::write_place_shard(
            tmp.path(),
            "part-00000",
            &rows,
            crate::shards::DescriptorColumn {
                values: &values,
                dims,
                dtype: crate::shards::DescriptorDtype::F32,
            },
            vec![],
            projjson,
        )
        .unwrap();
        let path = tmp.path().join(&info.path);
        let want = [0usize, 7, 8, 150, 299];
        let reader = crate::shards::DescriptorRows::open(&path).unwrap();
        assert!(reader.positioned(), "hevpr's own layout is read by position");
        let m = reader.read(&want).unwrap();
        assert_eq!((m.rows(), m.dims()), (5, dims));
        for (k, &r) in want.iter().enumerate() {
            assert_eq!(m.row_f32(k), values[r * dims..(r + 1) * dims].to_vec(), "row {r}");
        }
        assert!(reader.read(&[3, 3]).is_err());
        let e = reader.read(&[300]).unwrap_err().to_string();
        assert!(e.contains("has 300 rows; row 300"), "{e}");
    }
}
