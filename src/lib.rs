//! hevpr: height-aware map databases for aerial visual place recognition (HE-VPR).
//!
//! The pipeline runs forward through the modules: [`camera`] and [`levels`] (the geometry a recipe is
//! made of) -> [`recipe`] -> [`imagery`] -> [`tiles`] -> [`encoder`] -> [`quantise`] (compact codes of place descriptors) -> [`shards`] -> [`database`] (the
//! format on disk) -> [`indexer`] (the pipeline that writes it: build, update, parts) -> [`photo`] (what a
//! query photo says of itself, and its view framed for the tiles) -> [`search`] (lookups, images in and
//! answers out) -> [`serve`] and [`eval`] -> [`train`] (branches trained from the map's own imagery,
//! evaluated on held-out ground). [`heading`] names a lookup's heading and its source; [`render`]
//! simulates photos from the imagery for [`eval`] and [`train`]; [`kernel`] (exact inner products), [`error`], [`plot`], [`progress`],
//! [`staging`], [`checksum`], [`choice`], [`names`] and [`units`] serve them all. SQL over the shards is
//! the `hevpr-sql` crate beside this one.

pub mod camera;
pub mod checksum;
pub mod choice;
pub mod database;
pub mod encoder;
pub mod error;
pub mod eval;
pub mod heading;
pub mod imagery;
pub mod indexer;
pub mod kernel;
pub mod levels;
pub mod localise;
pub mod names;
pub mod photo;
pub mod plot;
pub mod progress;
pub mod quantise;
pub mod recipe;
pub mod render;
pub mod search;
pub mod serve;
pub mod shards;
pub mod staging;
pub mod tiles;
pub mod track;
pub mod train;
pub mod units;
