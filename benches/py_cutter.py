"""The Python peer of `hevpr tiles` for the benchmark: the same tiles (read from hevpr's tile index), the
same resampling (GDAL's warper through rasterio: average when shrinking, bilinear when enlarging), written
as PNG. Single process, like a typical rasterio tiler; run with --workers N for a process pool."""

import argparse
import os
import sys
import time
import warnings
from concurrent.futures import ProcessPoolExecutor

import numpy as np
import pyarrow.parquet as pq
import rasterio
import rasterio.errors
from rasterio.enums import Resampling
from rasterio.transform import from_origin
from rasterio.warp import reproject

PX = 224


def cut(args):
    src_path, rows, out = args
    with rasterio.open(src_path) as src:
        src_res = abs(src.transform.a)
        bands = [src.read(b) for b in (1, 2, 3)]
        for tile_id, x, y, side, epsg in rows:
            res = side / PX
            dst = np.zeros((4, PX, PX), dtype=np.float32)
            alg = Resampling.average if res > src_res else Resampling.bilinear
            transform = from_origin(x - side / 2, y + side / 2, res, res)
            for i, band in enumerate(bands):
                reproject(band, dst[i], src_transform=src.transform, src_crs=src.crs, dst_transform=transform,
                          dst_crs=f"EPSG:{epsg}", resampling=alg)
            rgb = np.clip(np.rint(dst[:3]), 0, 255).astype(np.uint8)
            with rasterio.open(os.path.join(out, tile_id + ".png"), "w", driver="PNG", width=PX, height=PX,
                               count=3, dtype="uint8") as f:
                f.write(rgb)
    return len(rows)


def main():
    warnings.filterwarnings("ignore", category=rasterio.errors.NotGeoreferencedWarning)
    ap = argparse.ArgumentParser()
    ap.add_argument("index")
    ap.add_argument("source")
    ap.add_argument("out")
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--limit", type=int, default=0)
    a = ap.parse_args()
    t = pq.read_table(a.index).to_pydict()
    rows = list(zip(t["tile_id"], t["x"], t["y"], t["footprint_m"], t["epsg"]))
    if a.limit:
        rows = rows[: a.limit]
    os.makedirs(a.out, exist_ok=True)
    start = time.perf_counter()
    chunks = [rows[i::a.workers] for i in range(a.workers)]
    if a.workers == 1:
        n = cut((a.source, rows, a.out))
    else:
        with ProcessPoolExecutor(a.workers) as ex:
            n = sum(ex.map(cut, [(a.source, c, a.out) for c in chunks]))
    dt = time.perf_counter() - start
    print(f"python-rasterio workers={a.workers} tiles={n} seconds={dt:.2f} tiles_per_s={n / dt:.1f}")


if __name__ == "__main__":
    sys.exit(main())
