//! `hevpr-sql`, which `hevpr sql` runs: one SQL statement over a database or a tile set, printed as a
//! table or JSON, or written to Parquet. Errors are one line, `hevpr: ...`, exit 2, as hevpr's.

use arrow::array::{Array, ArrayRef, AsArray, RecordBatch, StringArray};
use arrow::datatypes::{DataType, Field, Schema, SchemaRef};
use arrow::util::display::{ArrayFormatter, FormatOptions};
use clap::Parser;
use hevpr_sql::{Sql, SqlError};
use std::error::Error;
use std::io::Write;
use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::Arc;

fn main() -> ExitCode {
    let args = match SqlArgs::try_parse() {
        Ok(a) => a,
        Err(e) if e.use_stderr() => {
            let first = e.render().to_string();
            let first = first.lines().next().unwrap_or_default().trim_start_matches("error: ");
            eprintln!("hevpr: {first} (see hevpr sql --help)");
            return ExitCode::from(2);
        }
        Err(e) => e.exit(),
    };
    // A reader that goes away (`hevpr sql ... | head`) ends the output quietly.
    // SAFETY: setting a signal's disposition to its default has no preconditions.
    unsafe {
        libc::signal(libc::SIGPIPE, libc::SIG_DFL);
    }
    match run(args) {
        Ok(()) => ExitCode::SUCCESS,
        Err(err) => {
            eprintln!("hevpr: {err}");
            ExitCode::from(2)
        }
    }
}

/// Run SQL over a database's shards or a tile set's index (DataFusion).
///
/// A database gives the tables place, height (the live snapshot's shards) and levels; a tile set gives
/// tiles. `hevpr_ip(a, b)` is the inner product of two descriptors (f16, f32 or f64 lists), so
/// `ORDER BY hevpr_ip(descriptor, q.place) DESC` ranks like a lookup, after any join or filter.
///
/// Example: hevpr sql DB --table q=photo.parquet "SELECT p.tile_id, hevpr_ip(p.descriptor, q.place) AS s
/// FROM place p, q WHERE p.height_m BETWEEN 300 AND 400 ORDER BY s DESC LIMIT 10"
#[derive(Parser, Debug)]
#[command(name = "hevpr sql", version)]
struct SqlArgs {
    /// A database folder or a tile set folder.
    pub path: PathBuf,
    /// One SQL statement (DataFusion's dialect; `SHOW TABLES`, `DESCRIBE place` list what there is).
    pub statement: String,
    /// Register a Parquet file or folder as another table, for example `hevpr encode --out` descriptors.
    #[arg(long = "table", value_name = "NAME=PATH", value_parser = parse_table)]
    pub tables: Vec<(String, PathBuf)>,
    /// Print the rows as a JSON array of objects, every value in full.
    #[arg(long, conflicts_with = "out")]
    pub json: bool,
    /// Write the rows to this Parquet file (streamed, written aside, then renamed).
    #[arg(long)]
    pub out: Option<PathBuf>,
}

fn parse_table(s: &str) -> Result<(String, PathBuf), String> {
    match s.split_once('=') {
        Some((name, path)) if !name.is_empty() && !path.is_empty() => Ok((name.to_string(), PathBuf::from(path))),
        _ => Err(format!("{s:?} is not NAME=PATH")),
    }
}

fn run(a: SqlArgs) -> Result<(), Box<dyn Error>> {
    let sql = Sql::open(&a.path, &a.tables)?;
    if let Some(out) = &a.out {
        let rows = sql.write_parquet(&a.statement, out)?;
        eprintln!("{}: {rows} rows", out.display());
    } else if a.json {
        print_json(&sql, &a.statement)?;
    } else {
        let (schema, batches) = sql.query(&a.statement)?;
        let shown = batches.iter().map(shorten).collect::<Result<Vec<_>, _>>()?;
        let schema = shown
            .first()
            .map(|b| b.schema())
            .unwrap_or_else(|| shorten_schema(&schema));
        println!(
            "{}",
            arrow::util::pretty::pretty_format_batches_with_schema(schema, &shown)?
        );
        let rows: usize = batches.iter().map(|b| b.num_rows()).sum();
        println!("{rows} row{}", if rows == 1 { "" } else { "s" });
    }
    Ok(())
}

/// Streams the rows to stdout as one JSON array.
fn print_json(sql: &Sql, statement: &str) -> Result<(), SqlError> {
    let stdout_error = |e: &dyn std::fmt::Display| hevpr::error::FileError::new("stdout".as_ref(), e);
    let start = |_: &_| {
        Ok(arrow::json::WriterBuilder::new()
            .with_explicit_nulls(true)
            .build::<_, arrow::json::writer::JsonArray>(std::io::stdout().lock()))
    };
    let mut writer = sql.query_each(statement, start, |w, batch| {
        Ok(w.write(&batch).map_err(|e| stdout_error(&e))?)
    })?;
    writer.finish().map_err(|e| stdout_error(&e))?;
    writeln!(writer.into_inner()).map_err(|e| stdout_error(&e))?;
    Ok(())
}

/// Values of a list shown in the table; a descriptor's thousands of values would fill the screen.
const LIST_VALUES_SHOWN: usize = 3;

/// The batch as the table shows it: lists cut to their first values and their length, binary values
/// (WKB footprints) as their size.
fn shorten(b: &RecordBatch) -> Result<RecordBatch, arrow::error::ArrowError> {
    let columns = b.columns().iter().map(shorten_column).collect::<Result<Vec<_>, _>>()?;
    RecordBatch::try_new(shorten_schema(&b.schema()), columns)
}

fn shorten_schema(schema: &SchemaRef) -> SchemaRef {
    let fields = schema.fields().iter().map(|f| {
        if is_long(f.data_type()) {
            Arc::new(Field::new(f.name(), DataType::Utf8, true))
        } else {
            f.clone()
        }
    });
    Arc::new(Schema::new(fields.collect::<Vec<_>>()))
}

fn is_long(t: &DataType) -> bool {
    matches!(
        t,
        DataType::FixedSizeList(..)
            | DataType::List(_)
            | DataType::LargeList(_)
            | DataType::Binary
            | DataType::LargeBinary
    )
}

fn shorten_column(c: &ArrayRef) -> Result<ArrayRef, arrow::error::ArrowError> {
    if !is_long(c.data_type()) {
        return Ok(c.clone());
    }
    let options = FormatOptions::default();
    let text = (0..c.len()).map(|i| -> Result<Option<String>, arrow::error::ArrowError> {
        if c.is_null(i) {
            return Ok(None);
        }
        let values = match c.data_type() {
            DataType::FixedSizeList(..) => c.as_fixed_size_list().value(i),
            DataType::List(_) => c.as_list::<i32>().value(i),
            DataType::LargeList(_) => c.as_list::<i64>().value(i),
            DataType::Binary => return Ok(Some(format!("<{} bytes>", c.as_binary::<i32>().value(i).len()))),
            _ => return Ok(Some(format!("<{} bytes>", c.as_binary::<i64>().value(i).len()))),
        };
        let f = ArrayFormatter::try_new(values.as_ref(), &options)?;
        let n = values.len();
        let head = (0..n.min(LIST_VALUES_SHOWN))
            .map(|k| f.value(k).to_string())
            .collect::<Vec<_>>();
        Ok(Some(if n > LIST_VALUES_SHOWN {
            format!("[{}, … ({n} values)]", head.join(", "))
        } else {
            format!("[{}]", head.join(", "))
        }))
    });
    Ok(Arc::new(text.collect::<Result<StringArray, _>>()?))
}
