//! Command-line parsing and dispatch; each subcommand module only parses, calls the library and prints.

mod build;
mod check;
mod common;
mod encode;
mod eval;
mod flight;
mod index;
mod photo;
mod plan;
mod query;
mod serve;
mod sql;
mod synth;
mod tiles;
mod track;
mod train;
mod update;
mod weights;

use clap::{Parser, Subcommand};
use std::process::ExitCode;

/// Errors reach `main` as one line.
pub type CliResult = Result<ExitCode, Box<dyn std::error::Error>>;

#[derive(Parser, Debug)]
#[command(
    name = "hevpr",
    version,
    about = "Height-aware map databases for aerial visual place recognition"
)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Subcommand, Debug)]
pub enum Command {
    Plan(plan::PlanArgs),
    Tiles(tiles::TilesArgs),
    Build(build::BuildArgs),
    Assemble(build::AssembleArgs),
    Info(build::InfoArgs),
    Check(check::CheckArgs),
    Update(update::UpdateArgs),
    Rollback(update::RollbackArgs),
    Gc(update::GcArgs),
    Index(index::IndexArgs),
    Query(query::QueryArgs),
    Track(track::TrackArgs),
    Photo(photo::PhotoArgs),
    Serve(serve::ServeArgs),
    Eval(eval::EvalArgs),
    SynthQueries(synth::SynthArgs),
    SynthFlight(flight::FlightArgs),
    Train(train::TrainArgs),
    Weights(weights::WeightsArgs),
    Encode(encode::EncodeArgs),
    Sql(sql::SqlArgs),
}

/// Runs the command line of this process.
pub fn run() -> CliResult {
    let cli = match Cli::try_parse() {
        Ok(cli) => cli,
        Err(e) if e.use_stderr() && e.kind() != clap::error::ErrorKind::DisplayHelpOnMissingArgumentOrSubcommand => {
            return Err(one_line(&e).into())
        }
        Err(e) => e.exit(),
    };
    if !matches!(cli.command, Command::Serve(_)) {
        default_sigpipe();
    }
    dispatch(cli.command).map_err(common::with_flag_hint)
}

/// A clap error as README's one line: the message, then the usage and where the help is.
fn one_line(e: &clap::Error) -> String {
    let text = e.render().to_string();
    let mut parts = Vec::new();
    let mut usage = None;
    for line in text.lines().map(str::trim).filter(|l| !l.is_empty()) {
        if let Some(u) = line.strip_prefix("Usage: ") {
            usage = Some(u.to_string());
        } else if !line.starts_with("For more information") {
            parts.push(line.trim_start_matches("error: ").to_string());
        }
    }
    let mut out = parts.join(" ").replace(" tip: ", "; tip: ");
    if let Some(u) = usage {
        out.push_str(&format!(" (usage: {u}; see --help)"));
    } else {
        out.push_str(" (see --help)");
    }
    out
}

/// A command whose reader went away (`hevpr info DB | head -1`) ends quietly, as other Unix tools do,
/// instead of failing to print. The server keeps ignoring the signal: a client that hangs up must not
/// stop it.
fn default_sigpipe() {
    #[cfg(unix)]
    // SAFETY: setting a signal's disposition to its default has no preconditions.
    unsafe {
        libc::signal(libc::SIGPIPE, libc::SIG_DFL);
    }
}

fn dispatch(command: Command) -> CliResult {
    match command {
        Command::Plan(a) => plan::run(a),
        Command::Tiles(a) => tiles::run(a),
        Command::Build(a) => build::run_build(a),
        Command::Assemble(a) => build::run_assemble(a),
        Command::Info(a) => build::run_info(a),
        Command::Check(a) => check::run(a),
        Command::Update(a) => update::run_update(a),
        Command::Rollback(a) => update::run_rollback(a),
        Command::Gc(a) => update::run_gc(a),
        Command::Index(a) => index::run(a),
        Command::Query(a) => query::run(a),
        Command::Track(a) => track::run(a),
        Command::Photo(a) => photo::run(a),
        Command::Serve(a) => serve::run(a),
        Command::Eval(a) => eval::run(a),
        Command::Train(a) => train::run(a),
        Command::SynthQueries(a) => synth::run(a),
        Command::SynthFlight(a) => flight::run(a),
        Command::Weights(a) => weights::run(a),
        Command::Encode(a) => encode::run(a),
        Command::Sql(a) => sql::run(a),
    }
}

/// GDAL reports errors through return values, which hevpr turns into messages naming the file, so its
/// own printing of them is turned off; warnings are still shown.
pub fn quiet_gdal() {
    gdal::config::set_error_handler(|class, _code, msg| {
        if class == gdal::errors::CplErrType::Warning {
            eprintln!("hevpr: gdal warning: {msg}");
        }
    });
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::CommandFactory;

    #[test]
    fn cli_is_consistent() {
        Cli::command().debug_assert();
    }

    #[test]
    fn parses_plan_and_tiles() {
        let c = Cli::try_parse_from(["hevpr", "plan", "r.toml", "--json"]).unwrap();
        assert!(matches!(c.command, Command::Plan(ref a) if a.json));
        let c = Cli::try_parse_from(["hevpr", "tiles", "r.toml", "--out", "d", "--levels", "125,175"]).unwrap();
        assert!(matches!(c.command, Command::Tiles(ref a) if a.levels == vec![125, 175]));
        assert!(Cli::try_parse_from(["hevpr", "tiles", "r.toml"]).is_err());
        assert!(Cli::try_parse_from(["hevpr", "tiles", "r.toml", "--out", "d", "--levels", "x"]).is_err());
    }

    #[test]
    fn argument_errors_are_one_line() {
        for args in [
            vec!["hevpr", "build"],
            vec!["hevpr", "query", "db", "q.jpg", "--top", "x"],
            vec!["hevpr", "bogus"],
            vec!["hevpr", "plan", "r.toml", "--nope"],
        ] {
            let e = Cli::try_parse_from(&args).unwrap_err();
            let line = one_line(&e);
            assert!(!line.contains('\n') && !line.starts_with("error"), "{args:?}: {line}");
            assert!(line.contains("--help"), "{line}");
        }
        let e = Cli::try_parse_from(["hevpr", "build"]).unwrap_err();
        assert!(one_line(&e).contains("<RECIPE>"), "{}", one_line(&e));
    }
}
