//! SQL over a database's shards or a tile set's index, run by DataFusion, with hevpr's inner-product
//! kernel as the `hevpr_ip(descriptor, query)` function, so a user can join and filter before ranking.
//!
//! A database registers `place` and `height` from the live manifest's file list (never a folder listing,
//! which would see superseded snapshots' shards too) and `levels` from the manifest; a tile set registers
//! `tiles` (its index). More Parquet files or folders join under names of the user's choosing, for
//! example `hevpr encode` output as the queries.

use arrow::array::{
    Array, ArrayRef, AsArray, FixedSizeListArray, Float32Array, Float64Array, RecordBatch, UInt64Array,
};
use arrow::datatypes::{DataType, Field, Float16Type, Float32Type, Float64Type, Schema, SchemaRef};
use datafusion::common::{exec_err, plan_err};
use datafusion::datasource::file_format::parquet::ParquetFormat;
use datafusion::datasource::listing::{ListingOptions, ListingTable, ListingTableConfig, ListingTableUrl};
use datafusion::datasource::MemTable;
use datafusion::logical_expr::{ColumnarValue, ScalarFunctionArgs, ScalarUDF, ScalarUDFImpl, Signature, Volatility};
use datafusion::prelude::{SessionConfig, SessionContext};
use half::f16;
use hevpr::database::{DatabaseError, LevelEntry, Manifest, MANIFEST};
use hevpr::error::{AtPath, FileError, FileProblem};
use hevpr::search::{dot, dot_f16};
use hevpr::shards::{height_schema, place_schema};
use hevpr::tiles::{tile_index_schema, TILE_INDEX_FILE};
use parquet::arrow::ArrowWriter;
use parquet::file::metadata::KeyValue;
use parquet::file::properties::WriterProperties;
use std::borrow::Cow;
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// The name of the inner-product function in SQL.
pub const INNER_PRODUCT: &str = "hevpr_ip";

/// What can go wrong opening tables or running a statement.
#[derive(Debug, thiserror::Error)]
pub enum SqlError {
    #[error(transparent)]
    File(#[from] FileError),
    #[error(transparent)]
    Database(#[from] DatabaseError),
    /// DataFusion refused or failed the statement; `tables` are the names it could use.
    #[error("{}: SQL: {message} (tables: {tables})", source_path.display())]
    Statement {
        source_path: PathBuf,
        message: String,
        tables: String,
    },
}

/// A DataFusion session over one database or tile set, with its own runtime: callers stay synchronous.
pub struct Sql {
    /// The database or tile set opened.
    source: PathBuf,
    ctx: SessionContext,
    runtime: tokio::runtime::Runtime,
    /// The registered tables' names, in registration order.
    tables: Vec<String>,
}

impl Sql {
    /// Opens `path`: a database (its `manifest.json`) or a tile set (its `tiles.parquet`), then the
    /// user's `extra` tables, each a Parquet file or a folder of them.
    pub fn open(path: &Path, extra: &[(String, PathBuf)]) -> Result<Sql, SqlError> {
        let runtime = tokio::runtime::Builder::new_multi_thread()
            .enable_all()
            .build()
            .map_err(|e| FileError::new(path, format!("cannot start the SQL runtime: {e}")))?;
        let config = SessionConfig::new().with_information_schema(true);
        let ctx = SessionContext::new_with_config(config);
        ctx.register_udf(ScalarUDF::from(InnerProduct::new()));
        let mut sql = Sql {
            source: path.to_path_buf(),
            ctx,
            runtime,
            tables: Vec::new(),
        };
        let index = path.join(TILE_INDEX_FILE);
        if path.join(MANIFEST).is_file() {
            sql.register_database(path)?;
        } else if index.is_file() {
            sql.register_files("tiles", &index, std::slice::from_ref(&index), tile_index_schema())?;
        } else {
            return Err(SqlError::file(
                path,
                format!("is neither a database (no {MANIFEST}) nor a tile set (no {TILE_INDEX_FILE})"),
            ));
        }
        for (name, file) in extra {
            sql.register_user_table(name, file)?;
        }
        Ok(sql)
    }

    fn register_database(&mut self, db: &Path) -> Result<(), SqlError> {
        let m = Manifest::load(db)?;
        let (dtype, place_dims, height_dims) = (m.encoder.dtype, m.encoder.place_dims, m.encoder.height_dims);
        let place: Vec<PathBuf> = (m.levels.iter())
            .flat_map(|l| m.place_shards(l.index))
            .map(|s| db.join(&s.path))
            .collect();
        let height: Vec<PathBuf> = m.height_shard().map(|s| db.join(&s.path)).into_iter().collect();
        let manifest = db.join(MANIFEST);
        self.register_files("place", &manifest, &place, place_schema(dtype, place_dims))?;
        self.register_files("height", &manifest, &height, height_schema(dtype, height_dims))?;
        self.register_levels(&m, &manifest)
    }

    /// `levels`: one row per level of the manifest, to join with `place.level` and `height.level`.
    fn register_levels(&mut self, m: &Manifest, manifest: &Path) -> Result<(), SqlError> {
        let f = |n: &str, dt: DataType| Field::new(n, dt, false);
        let schema = Arc::new(Schema::new(vec![
            f("level", DataType::UInt32),
            f("centre_m", DataType::Float64),
            f("min_m", DataType::Float64),
            f("max_m", DataType::Float64),
            f("footprint_m", DataType::Float64),
            f("tiles", DataType::UInt64),
            f("dropped", DataType::UInt64),
        ]));
        let l = &m.levels;
        let floats =
            |g: fn(&LevelEntry) -> f64| -> ArrayRef { Arc::new(Float64Array::from_iter_values(l.iter().map(g))) };
        let counts = |g: fn(&LevelEntry) -> usize| -> ArrayRef {
            Arc::new(UInt64Array::from_iter_values(l.iter().map(|e| g(e) as u64)))
        };
        let batch = RecordBatch::try_new(
            schema.clone(),
            vec![
                Arc::new(arrow::array::UInt32Array::from_iter_values(
                    l.iter().map(|e| e.index as u32),
                )),
                floats(|e| e.centre_m),
                floats(|e| e.min_m),
                floats(|e| e.max_m),
                floats(|e| e.footprint_m),
                counts(|e| e.tiles),
                counts(|e| e.dropped),
            ],
        )
        .at(manifest)?;
        let table = MemTable::try_new(schema, vec![vec![batch]]).at(manifest)?;
        self.ctx.register_table("levels", Arc::new(table)).at(manifest)?;
        self.tables.push("levels".into());
        Ok(())
    }

    /// Registers `files` (named by `owner` in errors) as `name` with hevpr's own `schema`, so an empty
    /// list is an empty table and no footer is read to infer what hevpr already knows.
    fn register_files(
        &mut self,
        name: &str,
        owner: &Path,
        files: &[PathBuf],
        schema: SchemaRef,
    ) -> Result<(), SqlError> {
        if files.is_empty() {
            let table = MemTable::try_new(schema, vec![vec![]]).at(owner)?;
            self.ctx.register_table(name, Arc::new(table)).at(owner)?;
        } else {
            let urls = files.iter().map(|f| url(f)).collect::<Result<Vec<_>, _>>()?;
            let config = ListingTableConfig::new_with_multi_paths(urls)
                .with_listing_options(listing_options())
                .with_schema(schema);
            let table = ListingTable::try_new(config).at(owner)?;
            self.ctx.register_table(name, Arc::new(table)).at(owner)?;
        }
        self.tables.push(name.into());
        Ok(())
    }

    /// A user's Parquet file or folder, its schema read from the files.
    fn register_user_table(&mut self, name: &str, path: &Path) -> Result<(), SqlError> {
        if self.tables.iter().any(|t| t == name) {
            return Err(SqlError::file(path, format!("table name {name:?} is already taken")));
        }
        if !valid_name(name) {
            return Err(SqlError::file(
                path,
                format!("table name {name:?} is not a plain SQL name (letters, digits, _; not first a digit)"),
            ));
        }
        if !path.exists() {
            return Err(SqlError::file(path, "does not exist"));
        }
        let table_url = if path.is_dir() {
            let dir = path.canonicalize().at(path)?;
            ListingTableUrl::parse(format!("{}/", dir.display())).at(path)?
        } else {
            url(path)?
        };
        let options = listing_options();
        let state = self.ctx.state();
        let config = ListingTableConfig::new(table_url).with_listing_options(options);
        let config = self
            .runtime
            .block_on(config.infer_schema(&state))
            .map_err(|e| SqlError::file(path, format!("cannot read as Parquet: {}", clean(&e.to_string()))))?;
        let table = ListingTable::try_new(config).at(path)?;
        self.ctx.register_table(name, Arc::new(table)).at(path)?;
        self.tables.push(name.into());
        Ok(())
    }

    /// Plans and runs one statement, returning its schema and every row.
    pub fn query(&self, statement: &str) -> Result<(SchemaRef, Vec<RecordBatch>), SqlError> {
        self.query_each(
            statement,
            |schema| Ok((schema.clone(), Vec::new())),
            |(_, rows), batch| {
                rows.push(batch);
                Ok(())
            },
        )
    }

    /// Runs one statement and streams its rows, batch by batch, so an export of any size holds one batch
    /// in memory at a time: `start` makes the sink from the result's schema, `each` feeds it every batch,
    /// and the sink is returned.
    pub fn query_each<S>(
        &self,
        statement: &str,
        start: impl FnOnce(&SchemaRef) -> Result<S, SqlError>,
        mut each: impl FnMut(&mut S, RecordBatch) -> Result<(), SqlError>,
    ) -> Result<S, SqlError> {
        use futures::StreamExt;
        self.runtime.block_on(async {
            let df = self.ctx.sql(statement).await.map_err(|e| self.statement_error(e))?;
            let mut sink = start(&Arc::new(df.schema().as_arrow().clone()))?;
            let mut stream = df.execute_stream().await.map_err(|e| self.statement_error(e))?;
            while let Some(batch) = stream.next().await {
                each(&mut sink, batch.map_err(|e| self.statement_error(e))?)?;
            }
            Ok(sink)
        })
    }

    /// Runs one statement into the Parquet file `out`, streamed and written atomically
    /// ([`staging::write_atomic_with`](hevpr::staging::write_atomic_with)); the file's metadata records
    /// the statement and what it ran over. Returns the rows written.
    pub fn write_parquet(&self, statement: &str, out: &Path) -> Result<usize, SqlError> {
        let mut rows = 0;
        hevpr::staging::write_atomic_with(out, |file| {
            let start = |schema: &SchemaRef| {
                let kv = vec![
                    KeyValue::new("hevpr.sql".into(), statement.to_string()),
                    KeyValue::new("hevpr.sql_source".into(), self.source.display().to_string()),
                    KeyValue::new("hevpr.version".into(), env!("CARGO_PKG_VERSION").to_string()),
                ];
                let props = WriterProperties::builder().set_key_value_metadata(Some(kv)).build();
                Ok(ArrowWriter::try_new(file, schema.clone(), Some(props)).at(out)?)
            };
            let writer = self.query_each(statement, start, |w, batch| {
                rows += batch.num_rows();
                Ok(w.write(&batch).at(out)?)
            })?;
            writer.close().at(out)?;
            Ok::<(), SqlError>(())
        })?;
        Ok(rows)
    }

    fn statement_error(&self, e: datafusion::error::DataFusionError) -> SqlError {
        SqlError::Statement {
            source_path: self.source.clone(),
            message: clean(&e.to_string()),
            tables: self.tables.join(", "),
        }
    }
}

fn listing_options() -> ListingOptions {
    // The files' own key-value metadata (encoder identity, GeoParquet) differs between shards and would
    // block merging their schemas; the columns are what SQL sees.
    ListingOptions::new(Arc::new(ParquetFormat::default().with_skip_metadata(true))).with_file_extension(".parquet")
}

fn url(file: &Path) -> Result<ListingTableUrl, FileError> {
    let abs = file
        .canonicalize()
        .map_err(|e| FileError::new(file, format!("cannot open: {e}")))?;
    ListingTableUrl::parse(abs.to_string_lossy()).at(file)
}

fn valid_name(name: &str) -> bool {
    let mut chars = name.chars();
    chars.next().is_some_and(|c| c.is_ascii_alphabetic() || c == '_')
        && chars.all(|c| c.is_ascii_alphanumeric() || c == '_')
}

/// DataFusion's message without its backtrace hints and line breaks, as one line.
fn clean(message: &str) -> String {
    message.split_whitespace().collect::<Vec<_>>().join(" ")
}

/// `hevpr_ip(a, b)`: the inner product of two float vectors of equal length, each a column or a constant
/// (FixedSizeList or List of f16, f32 or f64), as f32; NULL where either is NULL. An f16 side is read
/// through the search kernel's fused widening, so scanning f16 shards costs what a lookup does.
#[derive(Debug, PartialEq, Eq, Hash)]
pub struct InnerProduct {
    signature: Signature,
}

impl InnerProduct {
    pub fn new() -> InnerProduct {
        InnerProduct {
            signature: Signature::any(2, Volatility::Immutable),
        }
    }
}

impl Default for InnerProduct {
    fn default() -> Self {
        Self::new()
    }
}

impl ScalarUDFImpl for InnerProduct {
    fn name(&self) -> &str {
        INNER_PRODUCT
    }

    fn signature(&self) -> &Signature {
        &self.signature
    }

    fn return_type(&self, args: &[DataType]) -> datafusion::error::Result<DataType> {
        for (i, t) in args.iter().enumerate() {
            if !is_float_list(t) {
                return plan_err!(
                    "{INNER_PRODUCT}: argument {} is {t}, not a list of f16, f32 or f64",
                    i + 1
                );
            }
        }
        Ok(DataType::Float32)
    }

    fn invoke_with_args(&self, args: ScalarFunctionArgs) -> datafusion::error::Result<ColumnarValue> {
        let rows = args.number_rows;
        let [a, b] = &args.args[..] else {
            return exec_err!("{INNER_PRODUCT} takes two arguments");
        };
        let (a, b) = (Side::new(a)?, Side::new(b)?);
        let mut out = Vec::with_capacity(rows);
        for i in 0..rows {
            out.push(match (a.row(i)?, b.row(i)?) {
                (Some(x), Some(y)) => Some(inner_product(&x, &y, i)?),
                _ => None,
            });
        }
        let array = Float32Array::from(out);
        Ok(ColumnarValue::Array(Arc::new(array)))
    }
}

/// Whether `hevpr_ip` takes an argument of type `t`: a list of floats, or NULL.
fn is_float_list(t: &DataType) -> bool {
    match t {
        DataType::FixedSizeList(f, _) | DataType::List(f) | DataType::LargeList(f) => {
            matches!(f.data_type(), DataType::Float16 | DataType::Float32 | DataType::Float64)
        }
        DataType::Null => true,
        _ => false,
    }
}

/// One vector, borrowed where the kernel can read it as stored.
enum Vector<'a> {
    F16(&'a [f16]),
    F32(Cow<'a, [f32]>),
}

impl Vector<'_> {
    fn len(&self) -> usize {
        match self {
            Vector::F16(v) => v.len(),
            Vector::F32(v) => v.len(),
        }
    }

    fn to_f32(&self) -> Vec<f32> {
        match self {
            Vector::F16(v) => v.iter().map(|x| x.to_f32()).collect(),
            Vector::F32(v) => v.to_vec(),
        }
    }
}

fn inner_product(a: &Vector, b: &Vector, row: usize) -> datafusion::error::Result<f32> {
    if a.len() != b.len() {
        return exec_err!(
            "{INNER_PRODUCT}: vectors of {} and {} values (row {row}); both must have the same length",
            a.len(),
            b.len()
        );
    }
    Ok(match (a, b) {
        (Vector::F32(x), Vector::F32(y)) => dot(x, y),
        (Vector::F16(x), Vector::F32(y)) => dot_f16(x, y),
        (Vector::F32(x), Vector::F16(y)) => dot_f16(y, x),
        (Vector::F16(x), Vector::F16(_)) => dot_f16(x, &b.to_f32()),
    })
}

/// One argument: a column of vectors, or a constant (NULL, or a vector widened to f32 once for every row).
enum Side {
    Column(ArrayRef),
    Constant(Option<Vec<f32>>),
}

impl Side {
    fn new(v: &ColumnarValue) -> datafusion::error::Result<Side> {
        Ok(match v {
            ColumnarValue::Array(a) => Side::Column(a.clone()),
            ColumnarValue::Scalar(s) => Side::Constant(vector_at(&s.to_array_of_size(1)?, 0)?.map(|v| v.to_f32())),
        })
    }

    fn row(&self, i: usize) -> datafusion::error::Result<Option<Vector<'_>>> {
        match self {
            Side::Column(a) => vector_at(a, i),
            Side::Constant(c) => Ok(c.as_deref().map(|v| Vector::F32(Cow::Borrowed(v)))),
        }
    }
}

/// Row `i` of a list array as a vector; None where the row is NULL.
fn vector_at(a: &ArrayRef, i: usize) -> datafusion::error::Result<Option<Vector<'_>>> {
    if a.data_type() == &DataType::Null || a.is_null(i) {
        return Ok(None);
    }
    let (values, start, len) = match a.data_type() {
        DataType::FixedSizeList(_, _) => {
            let l: &FixedSizeListArray = a.as_fixed_size_list();
            (l.values(), l.value_offset_at(i), l.value_length() as usize)
        }
        DataType::List(_) => {
            let o = a.as_list::<i32>().value_offsets();
            (a.as_list::<i32>().values(), o[i] as usize, (o[i + 1] - o[i]) as usize)
        }
        DataType::LargeList(_) => {
            let o = a.as_list::<i64>().value_offsets();
            (a.as_list::<i64>().values(), o[i] as usize, (o[i + 1] - o[i]) as usize)
        }
        t => return exec_err!("{INNER_PRODUCT}: {t} is not a list"),
    };
    // A NULL inside a vector has no value to multiply; refuse it instead of reading the slot beneath.
    if values.nulls().is_some_and(|n| n.slice(start, len).null_count() > 0) {
        return exec_err!("{INNER_PRODUCT}: a vector holds a NULL element (row {i})");
    }
    let range = start..start + len;
    Ok(Some(match values.data_type() {
        DataType::Float16 => Vector::F16(&values.as_primitive::<Float16Type>().values()[range]),
        DataType::Float32 => Vector::F32(Cow::Borrowed(&values.as_primitive::<Float32Type>().values()[range])),
        DataType::Float64 => Vector::F32(Cow::Owned(
            values.as_primitive::<Float64Type>().values()[range]
                .iter()
                .map(|&x| x as f32)
                .collect(),
        )),
        t => return exec_err!("{INNER_PRODUCT}: elements of {t} are not floats"),
    }))
}

#[cfg(test)]
mod tests {
    use super::*;
    use arrow::array::{Float16Array, ListArray};

    fn fsl_f16(rows: &[Vec<f32>]) -> ArrayRef {
        let dims = rows[0].len();
        let values = Float16Array::from_iter_values(rows.iter().flatten().map(|&x| f16::from_f32(x)));
        Arc::new(FixedSizeListArray::new(
            Arc::new(Field::new("item", DataType::Float16, false)),
            dims as i32,
            Arc::new(values),
            None,
        ))
    }

    fn invoke(a: ColumnarValue, b: ColumnarValue, rows: usize) -> datafusion::error::Result<ColumnarValue> {
        let f = InnerProduct::new();
        let field = |v: &ColumnarValue| Arc::new(Field::new("x", v.data_type(), true));
        f.invoke_with_args(ScalarFunctionArgs {
            arg_fields: vec![field(&a), field(&b)],
            args: vec![a, b],
            number_rows: rows,
            return_field: Arc::new(Field::new("ip", DataType::Float32, true)),
            config_options: Default::default(),
        })
    }

    #[test]
    fn inner_products_of_f16_columns_with_a_constant_list_and_a_column() {
        let rows = vec![vec![1.0, 2.0, 3.0], vec![0.5, -1.0, 0.25], vec![0.0, 0.0, 4.0]];
        let col = fsl_f16(&rows);
        let q = ListArray::from_iter_primitive::<Float32Type, _, _>([Some(vec![Some(1.0), Some(0.5), Some(-1.0)])]);
        let q = datafusion::scalar::ScalarValue::try_from_array(&q, 0).unwrap();
        let out = invoke(ColumnarValue::Array(col.clone()), ColumnarValue::Scalar(q), 3).unwrap();
        let out = out.to_array(3).unwrap();
        let got: Vec<f32> = out.as_primitive::<Float32Type>().values().to_vec();
        assert_eq!(got, vec![1.0 + 1.0 - 3.0, 0.5 - 0.5 - 0.25, -4.0]);
        let same = invoke(ColumnarValue::Array(col.clone()), ColumnarValue::Array(col), 3).unwrap();
        let same = same.to_array(3).unwrap();
        let got: Vec<f32> = same.as_primitive::<Float32Type>().values().to_vec();
        assert_eq!(got, vec![14.0, 0.25 + 1.0 + 0.0625, 16.0]);
    }

    #[test]
    fn unequal_lengths_and_null_elements_are_errors_and_null_rows_null() {
        let col = fsl_f16(&[vec![1.0, 2.0], vec![3.0, 4.0]]);
        let short = ListArray::from_iter_primitive::<Float32Type, _, _>([Some(vec![Some(1.0)]), None]);
        let e = invoke(
            ColumnarValue::Array(col.clone()),
            ColumnarValue::Array(Arc::new(short)),
            2,
        )
        .unwrap_err();
        assert!(e.to_string().contains("vectors of 2 and 1 values (row 0)"), "{e}");
        let holes = ListArray::from_iter_primitive::<Float32Type, _, _>([Some(vec![Some(1.0), None]), None]);
        let e = invoke(
            ColumnarValue::Array(col.clone()),
            ColumnarValue::Array(Arc::new(holes)),
            2,
        )
        .unwrap_err();
        assert!(e.to_string().contains("NULL element"), "{e}");
        let with_null = ListArray::from_iter_primitive::<Float32Type, _, _>([None, Some(vec![Some(1.0), Some(1.0)])]);
        let out = invoke(ColumnarValue::Array(col), ColumnarValue::Array(Arc::new(with_null)), 2).unwrap();
        let out = out.to_array(2).unwrap();
        let out = out.as_primitive::<Float32Type>();
        assert!(out.is_null(0));
        assert_eq!(out.value(1), 7.0);
    }

    #[test]
    fn only_float_lists_are_accepted() {
        let f = InnerProduct::new();
        let list = |t: DataType| DataType::List(Arc::new(Field::new("item", t, true)));
        assert!(f
            .return_type(&[list(DataType::Float16), list(DataType::Float64)])
            .is_ok());
        let e = f.return_type(&[list(DataType::Float32), DataType::Utf8]).unwrap_err();
        assert!(e.to_string().contains("argument 2 is Utf8"), "{e}");
        assert!(f
            .return_type(&[list(DataType::Int32), list(DataType::Float32)])
            .is_err());
    }
}
