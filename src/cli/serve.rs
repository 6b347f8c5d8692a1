//! `hevpr serve`: the HTTP API.

use super::common::SearchArgs;
use super::CliResult;
use clap::Args;
use hevpr::serve::{self, Limits, ServeOptions};
use std::io::Write;
use std::net::SocketAddr;
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;

/// Answer lookups over HTTP (POST /v1/locate, GET /v1/info, /v1/health, /metrics, map tiles under
/// /v1/map/) and serve the map page at /.
///
/// Example: hevpr serve build/sample-db --addr 127.0.0.1:8080, then
/// curl --data-binary @photo.jpg 'http://127.0.0.1:8080/v1/locate?heights_top=5&top=5'
#[derive(Args, Debug)]
#[command(next_help_heading = "Limits")]
pub struct ServeArgs {
    /// The database directory.
    pub db: PathBuf,
    /// Address to listen on (port 0 picks a free port, printed on stdout).
    #[arg(long, default_value = "127.0.0.1:8080")]
    pub addr: SocketAddr,
    #[command(flatten)]
    pub search: SearchArgs,
    /// Largest request body.
    #[arg(long, default_value = "32MiB", value_name = "BYTES")]
    pub max_body: bytesize::ByteSize,
    /// Largest image, in pixels (width x height), checked before decoding.
    #[arg(long, default_value_t = Limits::DEFAULT.max_pixels)]
    pub max_pixels: u64,
    /// Queries encoded together at most.
    #[arg(long, default_value_t = ServeOptions::DEFAULT.max_batch)]
    pub max_batch: usize,
    /// Queries waiting for the encoder at most; more are answered 503.
    #[arg(long, default_value_t = ServeOptions::DEFAULT.queue)]
    pub queue: usize,
    /// Milliseconds between checks of the manifest for a new snapshot.
    #[arg(long, default_value_t = ServeOptions::DEFAULT.poll.as_millis() as u64)]
    pub poll_ms: u64,
}

pub fn run(a: ServeArgs) -> CliResult {
    if a.max_batch == 0 || a.queue == 0 || a.poll_ms == 0 {
        return Err("--max-batch, --queue and --poll-ms must be at least 1".into());
    }
    let locator = a.search.open(&a.db)?;
    let opts = ServeOptions {
        limits: Limits {
            max_body_bytes: usize::try_from(a.max_body.as_u64()).unwrap_or(usize::MAX),
            max_pixels: a.max_pixels,
            ..Limits::default()
        },
        max_batch: a.max_batch,
        queue: a.queue,
        poll: Duration::from_millis(a.poll_ms),
        memory_budget_bytes: a.search.memory_budget.as_u64(),
    };
    let snapshot = locator.searcher().manifest.snapshot;
    let db = a.db.display().to_string();
    serve::run(locator, a.addr, opts, |addr| {
        println!("hevpr serve: listening on http://{addr} (snapshot {snapshot} of {db})");
        let _ = std::io::stdout().flush();
    })?;
    Ok(ExitCode::SUCCESS)
}
