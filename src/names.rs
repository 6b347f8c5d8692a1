//! Column and metadata key names of every Parquet file hevpr writes: the tile index, the place and
//! height shards, descriptor tables (`hevpr encode`, eval reports). Defined once; schemas/ documents them.

/// Column names.
pub mod col {
    /// The Hive partition key of a level's folder (`centre_m=<centre m>`), in tile sets and databases.
    /// Not `level`: that is an in-file column (the level's index), and Hive-aware readers (DataFusion,
    /// pyarrow.dataset, DuckDB) refuse a key that repeats a column.
    pub const LEVEL_DIR_KEY: &str = "centre_m";
    pub const TILE_ID: &str = "tile_id";
    pub const SAMPLE_ID: &str = "sample_id";
    pub const LEVEL: &str = "level";
    pub const HEIGHT_M: &str = "height_m";
    pub const FOOTPRINT_M: &str = "footprint_m";
    pub const X: &str = "x";
    pub const Y: &str = "y";
    pub const EPSG: &str = "epsg";
    pub const LON: &str = "lon";
    pub const LAT: &str = "lat";
    pub const GEOMETRY: &str = "geometry";
    pub const SOURCE: &str = "source";
    pub const SOURCE_DATE: &str = "source_date";
    pub const SOURCE_FINGERPRINT: &str = "source_fingerprint";
    pub const VALID_FRACTION: &str = "valid_fraction";
    pub const PATH: &str = "path";
    pub const DESCRIPTOR: &str = "descriptor";
    /// Descriptor tables: the image a row describes, and its two descriptors.
    pub const IMAGE: &str = "image";
    pub const HEIGHT: &str = "height";
    pub const PLACE: &str = "place";
    /// Compact index files: a code's inverted list, its bytes; a codebook row's part, subspace, centroid
    /// and values.
    pub const LIST: &str = "list";
    pub const CODE: &str = "code";
    pub const PART: &str = "part";
    pub const SUBSPACE: &str = "subspace";
    pub const CENTROID: &str = "centroid";
    pub const VALUES: &str = "values";
}

/// Parquet key-value metadata keys.
pub mod meta {
    /// Encoder identity (JSON).
    pub const ENCODER: &str = "hevpr.encoder";
    /// `place` or `height`.
    pub const KIND: &str = "hevpr.kind";
    /// EPSG code of x, y and geometry.
    pub const EPSG: &str = "hevpr.epsg";
    /// Descriptor dimensions.
    pub const DIMS: &str = "hevpr.dims";
    /// hevpr's version.
    pub const VERSION: &str = "hevpr.version";
    /// The recipe's TOML text.
    pub const RECIPE: &str = "hevpr.recipe";
    /// The imagery sources (JSON).
    pub const SOURCES: &str = "hevpr.sources";
    /// The sha256 of the codebook file a codes shard was encoded with.
    pub const CODEBOOK: &str = "hevpr.codebook_sha256";
    /// The place shard (path in the database) whose rows a codes shard encodes, in its order.
    pub const PLACE_SHARD: &str = "hevpr.place_shard";
    /// A codebook's index (JSON: kind, dims, bytes per tile, lists, seed, training rows).
    pub const INDEX: &str = "hevpr.index";
    /// GeoParquet metadata.
    pub const GEO: &str = "geo";
}
