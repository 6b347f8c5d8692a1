"""Reads an hevpr database's map with tifffile and imagecodecs alone (no GDAL) and checks it against the
manifest and against a tile set cut from the same recipe: a tiled JPEG GeoTIFF with overviews and a mask,
georeferenced as the manifest's grid says, whose pixels under each tile's footprint are the tile's.

    python tests/independent/check_map.py DB TILES
"""

import hashlib
import json
import os
import sys

import numpy as np
import pyarrow.parquet as pq
import tifffile
from PIL import Image

db, tiles_dir = sys.argv[1], sys.argv[2]
m = json.load(open(os.path.join(db, "manifest.json")))["map"]
path = os.path.join(db, m["path"])
data = open(path, "rb").read()
assert hashlib.sha256(data).hexdigest() == m["sha256"], path
assert len(data) == m["bytes"], path
g = m["grid"]
with tifffile.TiffFile(path) as tif:
    page = tif.pages[0]
    assert page.is_tiled and (page.tilewidth, page.tilelength) == (512, 512), path
    assert page.compression == tifffile.COMPRESSION.JPEG, page.compression
    assert (page.imagewidth, page.imagelength) == (g["width_px"], g["height_px"]), (page.shape, g)
    scale = page.tags["ModelPixelScaleTag"].value
    tie = page.tags["ModelTiepointTag"].value
    assert abs(scale[0] - g["gsd_m"]) < 1e-9 and abs(scale[1] - g["gsd_m"]) < 1e-9, scale
    assert abs(tie[3] - g["min_x_m"]) < 1e-6 and abs(tie[4] - g["max_y_m"]) < 1e-6, tie
    assert int(page.geotiff_tags["ProjectedCSTypeGeoKey"]) == g["epsg"], page.geotiff_tags
    pages = list(tif.pages)
    overviews = [p for p in pages[1:] if p.is_reduced and not p.is_mask]
    masks = [p for p in pages if p.is_mask]
    assert overviews or max(g["width_px"], g["height_px"]) <= 512, "no overview"
    assert masks, "no mask"
    rgb = page.asarray()
    mask = masks[0].asarray()
assert rgb.shape == (g["height_px"], g["width_px"], 3), rgb.shape
assert mask.shape[:2] == rgb.shape[:2], mask.shape

image = Image.fromarray(rgb)
index = pq.read_table(os.path.join(tiles_dir, "tiles.parquet")).to_pylist()
worst = 0.0
for t in index:
    half = t["footprint_m"] / 2
    box = (
        (t["x"] - half - g["min_x_m"]) / g["gsd_m"],
        (g["max_y_m"] - (t["y"] + half)) / g["gsd_m"],
        (t["x"] + half - g["min_x_m"]) / g["gsd_m"],
        (g["max_y_m"] - (t["y"] - half)) / g["gsd_m"],
    )
    tile = np.asarray(Image.open(os.path.join(tiles_dir, t["path"])).convert("RGB"), dtype=np.float64)
    px = tile.shape[0]
    crop = np.asarray(image.transform((px, px), Image.Transform.EXTENT, box, Image.Resampling.BILINEAR), dtype=np.float64)
    diff = np.abs(crop - tile).mean()
    worst = max(worst, diff)
    assert diff < 10, f"{t['tile_id']}: the map differs from the tile by {diff:.1f} on average"
print(
    f"tifffile agrees with the manifest's map: {g['width_px']} x {g['height_px']} px at {g['gsd_m']} m, "
    f"{len(overviews)} overview(s), a mask; {len(index)} tiles within {worst:.1f} of it on average"
)
