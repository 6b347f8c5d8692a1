//! Web map tiles of a map: the tile matrix sets a map is served in (its own metric CRS, which the map page
//! draws in, and WebMercatorQuad, which QGIS and web maps add by URL), the ground window of each tile, and
//! a tile's pixels encoded as JPEG where the map covers it whole, else PNG with alpha.

use super::GroundWindow;
use crate::units::{Epsg, Metres};
use serde::Serialize;

/// Side of a web map tile, pixels.
pub const TILE_PX: usize = 256;
/// JPEG quality of served tiles (the `image` crate's scale, 1-100).
pub const TILE_JPEG_QUALITY: u8 = 85;
/// Half the side of the square Web Mercator projects the world onto, metres of EPSG:3857.
const WEB_MERCATOR_HALF_M: f64 = 20_037_508.342_789_244;
/// The deepest zoom served past the one whose pixel is the map's own: the page magnifies that far.
const OVERZOOM: u8 = 2;

/// Which tile matrix set: the map's own CRS, or the web's.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize)]
pub enum TmsId {
    /// The database's metric CRS: tile (0, 0, 0) holds the whole map, from its north-west corner, and a
    /// tile pixel at the deepest native zoom is one map pixel.
    #[serde(rename = "native")]
    Native,
    /// OGC's WebMercatorQuad (EPSG:3857), the XYZ scheme of web maps.
    WebMercatorQuad,
}

impl TmsId {
    pub const ALL: [TmsId; 2] = [TmsId::Native, TmsId::WebMercatorQuad];

    pub fn name(self) -> &'static str {
        match self {
            TmsId::Native => "native",
            TmsId::WebMercatorQuad => "WebMercatorQuad",
        }
    }

    pub fn parse(s: &str) -> Option<TmsId> {
        TmsId::ALL.into_iter().find(|t| t.name() == s)
    }
}

/// A tile matrix set: square tiles of [`TILE_PX`], each zoom halving the previous zoom's tile side.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct TileMatrixSet {
    pub id: TmsId,
    pub epsg: Epsg,
    /// The north-west corner of tile (0, 0) at every zoom, metres of `epsg`.
    pub origin_x_m: f64,
    pub origin_y_m: f64,
    /// Ground side of the one tile of zoom 0, metres of `epsg`.
    pub zoom0_side_m: f64,
    /// The zoom whose tile pixel is about the map's own pixel.
    pub native_zoom: u8,
    /// The deepest zoom served.
    pub max_zoom: u8,
}

impl TileMatrixSet {
    /// The map's own tile matrix set: a map of `width_m` x `height_m` from (`west_m`, `north_m`) in
    /// `epsg`, `gsd_m` a pixel.
    pub fn native(epsg: Epsg, (west_m, north_m): (f64, f64), (width_m, height_m): (f64, f64), gsd_m: f64) -> Self {
        let tiles = width_m.max(height_m) / (TILE_PX as f64 * gsd_m);
        let native_zoom = tiles.log2().ceil().clamp(0.0, 28.0) as u8;
        TileMatrixSet {
            id: TmsId::Native,
            epsg,
            origin_x_m: west_m,
            origin_y_m: north_m,
            zoom0_side_m: TILE_PX as f64 * gsd_m * f64::from(1u32 << native_zoom),
            native_zoom,
            max_zoom: native_zoom + OVERZOOM,
        }
    }

    /// WebMercatorQuad down to the zoom whose pixel is finer than `gsd_m` on the ground at `lat_deg`.
    pub fn web_mercator(gsd_m: f64, lat_deg: f64) -> Self {
        // A Web Mercator metre is 1 / cos(latitude) ground metres.
        let ground_zoom0_px = 2.0 * WEB_MERCATOR_HALF_M * lat_deg.to_radians().cos() / TILE_PX as f64;
        let native_zoom = (ground_zoom0_px / gsd_m).log2().ceil().clamp(0.0, 24.0) as u8;
        TileMatrixSet {
            id: TmsId::WebMercatorQuad,
            epsg: Epsg(3857),
            origin_x_m: -WEB_MERCATOR_HALF_M,
            origin_y_m: WEB_MERCATOR_HALF_M,
            zoom0_side_m: 2.0 * WEB_MERCATOR_HALF_M,
            native_zoom,
            max_zoom: native_zoom + OVERZOOM,
        }
    }

    /// Ground side of a tile at `z`, metres of the set's CRS.
    pub fn tile_side_m(&self, z: u8) -> f64 {
        self.zoom0_side_m / f64::from(1u32 << z)
    }

    /// The ground window of tile (`z`, `x`, `y`), or `None` past the deepest zoom or the set's edge.
    pub fn window(&self, z: u8, x: u32, y: u32) -> Option<GroundWindow> {
        if z > self.max_zoom || x >= 1u32 << z || y >= 1u32 << z {
            return None;
        }
        let side = self.tile_side_m(z);
        Some(GroundWindow {
            min_x: Metres(self.origin_x_m + f64::from(x) * side),
            max_y: Metres(self.origin_y_m - f64::from(y) * side),
            side: Metres(side),
            epsg: self.epsg,
        })
    }

    /// The set as OGC's TileMatrixSet JSON (2.0): one matrix a zoom.
    pub fn ogc_json(&self) -> serde_json::Value {
        let matrices: Vec<serde_json::Value> = (0..=self.max_zoom)
            .map(|z| {
                let n = 1u32 << z;
                let cell = self.tile_side_m(z) / TILE_PX as f64;
                serde_json::json!({
                    "id": z.to_string(), "scaleDenominator": cell / 0.28e-3, "cellSize": cell,
                    "cornerOfOrigin": "topLeft", "pointOfOrigin": [self.origin_x_m, self.origin_y_m],
                    "tileWidth": TILE_PX, "tileHeight": TILE_PX, "matrixWidth": n, "matrixHeight": n,
                })
            })
            .collect();
        serde_json::json!({
            "id": self.id.name(),
            "crs": format!("http://www.opengis.net/def/crs/EPSG/0/{}", self.epsg.0),
            "orderedAxes": ["E", "N"],
            "tileMatrices": matrices,
        })
    }
}

/// How a tile is encoded.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum TileFormat {
    Jpeg,
    Png,
    /// JPEG when the map covers the whole tile, else PNG with alpha.
    Auto,
}

impl TileFormat {
    /// The format a tile path's extension names: none (auto), `jpg`, `jpeg` or `png`.
    pub fn from_extension(ext: Option<&str>) -> Option<TileFormat> {
        match ext {
            None => Some(TileFormat::Auto),
            Some("jpg" | "jpeg") => Some(TileFormat::Jpeg),
            Some("png") => Some(TileFormat::Png),
            Some(_) => None,
        }
    }
}

/// An encoded tile: its bytes and content type.
#[derive(Debug, Clone)]
pub struct EncodedTile {
    pub bytes: Vec<u8>,
    pub content_type: &'static str,
}

/// Encodes `rgba` ([`TILE_PX`] square, row-major) as `format` asks; JPEG drops the alpha (uncovered pixels
/// black).
pub fn encode_tile(rgba: &[u8], format: TileFormat) -> Result<EncodedTile, image::ImageError> {
    let covered = rgba.chunks_exact(4).all(|p| p[3] == 255);
    let jpeg = match format {
        TileFormat::Jpeg => true,
        TileFormat::Png => false,
        TileFormat::Auto => covered,
    };
    let side = TILE_PX as u32;
    let mut bytes = Vec::new();
    if jpeg {
        let rgb: Vec<u8> = rgba.chunks_exact(4).flat_map(|p| [p[0], p[1], p[2]]).collect();
        image::codecs::jpeg::JpegEncoder::new_with_quality(&mut bytes, TILE_JPEG_QUALITY).encode(
            &rgb,
            side,
            side,
            image::ExtendedColorType::Rgb8,
        )?;
        Ok(EncodedTile {
            bytes,
            content_type: "image/jpeg",
        })
    } else {
        use image::ImageEncoder;
        image::codecs::png::PngEncoder::new(&mut bytes).write_image(
            rgba,
            side,
            side,
            image::ExtendedColorType::Rgba8,
        )?;
        Ok(EncodedTile {
            bytes,
            content_type: "image/png",
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_native_set_holds_the_map_in_one_tile_and_reaches_its_pixel() {
        // 10 km x 6 km at 5 m: 2000 px across, 8 tiles of 256 px, so zoom 3 is the map's own pixel.
        let t = TileMatrixSet::native(Epsg(32618), (500_000.0, 2_000_000.0), (10_000.0, 6_000.0), 5.0);
        assert_eq!(t.native_zoom, 3);
        assert_eq!(t.tile_side_m(3), 256.0 * 5.0);
        assert!(t.zoom0_side_m >= 10_000.0);
        let w = t.window(3, 1, 2).unwrap();
        assert_eq!((w.min_x.0, w.max_y.0, w.side.0), (501_280.0, 1_997_440.0, 1280.0));
        assert!(t.window(3, 8, 0).is_none() && t.window(t.max_zoom + 1, 0, 0).is_none());
    }

    #[test]
    fn web_mercator_tiles_are_the_xyz_scheme() {
        let t = TileMatrixSet::web_mercator(5.0, 18.5);
        let w = t.window(1, 1, 0).unwrap();
        assert_eq!((w.min_x.0, w.max_y.0), (0.0, WEB_MERCATOR_HALF_M));
        // At 18.5 degrees a zoom-15 pixel is 4.5 m on the ground: finer than 5 m; zoom 14's is not.
        assert_eq!(t.native_zoom, 15);
    }

    #[test]
    fn auto_tiles_are_jpeg_when_covered_and_png_at_the_edges() {
        let mut rgba = vec![255u8; TILE_PX * TILE_PX * 4];
        assert_eq!(encode_tile(&rgba, TileFormat::Auto).unwrap().content_type, "image/jpeg");
        rgba[3] = 0;
        let png = encode_tile(&rgba, TileFormat::Auto).unwrap();
        assert_eq!(png.content_type, "image/png");
        let back = image::load_from_memory(&png.bytes).unwrap().to_rgba8();
        assert_eq!(back.get_pixel(0, 0)[3], 0);
        assert_eq!(back.get_pixel(1, 0)[3], 255);
    }
}
