//! hevpr: height-aware map databases for aerial visual place recognition (HE-VPR).
//!
//! The pipeline runs forward through the modules: [`recipe`] -> [`camera`] and [`levels`] ->
//! [`imagery`] -> [`tiles`] -> [`encoder`] -> [`shards`] -> [`database`] -> [`search`].

pub mod camera;
pub mod database;
pub mod encoder;
pub mod eval;
pub mod imagery;
pub mod levels;
pub mod recipe;
pub mod search;
pub mod serve;
pub mod shards;
pub mod staging;
pub mod tiles;
pub mod units;
