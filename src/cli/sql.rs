//! `hevpr sql`: runs `hevpr-sql` (crates/hevpr-sql, DataFusion), which is built apart so that the rest of
//! hevpr compiles without DataFusion.

use super::CliResult;
use clap::Args;
use std::ffi::OsString;
use std::path::PathBuf;

/// The variable that names the `hevpr-sql` binary, where it is not beside `hevpr` or on PATH.
const SQL_BINARY_ENV: &str = "HEVPR_SQL";
const SQL_BINARY: &str = "hevpr-sql";

/// Run SQL over a database's shards or a tile set's index (DataFusion, in the hevpr-sql binary).
///
/// Tables place, height and levels (a database) or tiles (a tile set), and hevpr_ip(a, b), the inner
/// product of two descriptors; `hevpr sql --help` lists the options.
///
/// Example: hevpr sql DB --table q=photo.parquet "SELECT p.tile_id, hevpr_ip(p.descriptor, q.place) AS s
/// FROM place p, q ORDER BY s DESC LIMIT 10"
#[derive(Args, Debug)]
#[command(disable_help_flag = true)]
pub struct SqlArgs {
    /// PATH STATEMENT [--table NAME=PATH] [--json | --out F.parquet], as hevpr-sql takes them.
    #[arg(trailing_var_arg = true, allow_hyphen_values = true, num_args = 0..)]
    pub args: Vec<OsString>,
}

/// Where `hevpr-sql` is: `$HEVPR_SQL`, else beside this executable, else on PATH.
fn sql_binary() -> Result<PathBuf, String> {
    if let Some(p) = std::env::var_os(SQL_BINARY_ENV) {
        let p = PathBuf::from(p);
        return if p.is_file() {
            Ok(p)
        } else {
            Err(format!("{}: ${SQL_BINARY_ENV} names no file", p.display()))
        };
    }
    let beside = std::env::current_exe().ok().map(|e| e.with_file_name(SQL_BINARY));
    let on_path = std::env::var_os("PATH")
        .into_iter()
        .flat_map(|p| std::env::split_paths(&p).collect::<Vec<_>>())
        .map(|d| d.join(SQL_BINARY));
    beside.into_iter().chain(on_path).find(|p| p.is_file()).ok_or_else(|| {
        format!(
            "{SQL_BINARY}: not built (hevpr sql runs it; it is looked for beside hevpr, on PATH and in \
             ${SQL_BINARY_ENV}): build it with `cargo build --release -p hevpr-sql`"
        )
    })
}

pub fn run(a: SqlArgs) -> CliResult {
    let bin = sql_binary()?;
    let err = exec(std::process::Command::new(&bin).args(&a.args));
    Err(format!("{}: cannot run: {err}", bin.display()).into())
}

/// Replaces this process with `cmd` (returns only when that fails), so its output, signals and exit
/// status are the user's directly.
#[cfg(unix)]
fn exec(cmd: &mut std::process::Command) -> std::io::Error {
    use std::os::unix::process::CommandExt;
    cmd.exec()
}

/// Runs `cmd` and exits with its status (returns only when it cannot start).
#[cfg(not(unix))]
fn exec(cmd: &mut std::process::Command) -> std::io::Error {
    match cmd.status() {
        Ok(s) => std::process::exit(s.code().unwrap_or(1)),
        Err(e) => e,
    }
}
