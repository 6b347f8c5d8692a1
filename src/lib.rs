//! hevpr: height-aware map databases for aerial visual place recognition (HE-VPR).
//!
//! The pipeline runs forward through the modules: [`recipe`] -> [`camera`] and [`levels`] ->
//! [`imagery`] -> [`tiles`] -> [`encoder`] -> [`shards`] -> [`database`] (the format on disk) ->
//! [`build`] (the pipeline that writes it) -> [`search`] (lookups, images in and answers out) ->
//! [`serve`], [`eval`] and [`sql`] -> [`train`] (branches trained from the map's own imagery, evaluated on
//! held-out ground). [`error`], [`staging`], [`checksum`], [`names`] and [`units`] serve them all.

pub mod build;
pub mod camera;
pub mod checksum;
pub mod database;
pub mod encoder;
pub mod error;
pub mod eval;
pub mod heading;
pub mod imagery;
pub mod levels;
pub mod names;
pub mod recipe;
pub mod search;
pub mod serve;
pub mod shards;
#[cfg(feature = "sql")]
pub mod sql;
pub mod staging;
pub mod tiles;
pub mod train;
pub mod units;
