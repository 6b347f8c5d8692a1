//! hevpr's integration tests, one module per area, linked into one test binary: the `hevpr` binary
//! run on real files (GeoTIFFs, Parquet shards, a server on loopback) and the library's public API.

mod bad_input;
mod build;
mod common;
mod encode_cli;
mod encoder;
mod eval;
mod heading;
mod hostile;
mod index;
mod localise;
mod map;
mod map_page;
mod parts;
mod photo;
mod precision;
mod realism;
mod recipe_schema;
mod search;
mod selfcheck;
mod serve;
mod shard_schemas;
mod sql;
mod tiles;
mod track;
mod train;
mod update;
