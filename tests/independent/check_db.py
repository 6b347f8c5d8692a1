"""Reads an hevpr database with pyarrow alone and checks it against `hevpr info --json`: the manifest,
every shard's rows, schema, checksum and descriptors, and the GeoParquet metadata of place shards.

    python tests/independent/check_db.py DB INFO.json
"""

import hashlib
import json
import os
import sys

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

db, info_path = sys.argv[1], sys.argv[2]
info = json.load(open(info_path))
manifest = json.load(open(os.path.join(db, "manifest.json")))
assert manifest["snapshot"] == info["snapshot"], "snapshot"
assert manifest["encoder"] == info["encoder"], "encoder identity"
assert sum(s["bytes"] for s in manifest["shards"]) == info["total_bytes"], "bytes"
dims = {"place": manifest["encoder"]["place_dims"], "height": manifest["encoder"]["height_dims"]}
value_type = pa.float16() if manifest["encoder"]["dtype"] == "f16" else pa.float32()
tiles = {}
for s in manifest["shards"]:
    path = os.path.join(db, s["path"])
    data = open(path, "rb").read()
    assert hashlib.sha256(data).hexdigest() == s["sha256"], path
    assert len(data) == s["bytes"], path
    t = pq.read_table(path)
    assert t.num_rows == s["rows"], path
    d = t.schema.field("descriptor").type
    assert pa.types.is_fixed_size_list(d) and d.list_size == dims[s["kind"]] and d.value_type == value_type, (path, d)
    vec = np.asarray(t.column("descriptor").combine_chunks().flatten().to_numpy(zero_copy_only=False), dtype=np.float32)
    norms = np.linalg.norm(vec.reshape(t.num_rows, -1), axis=1)
    assert np.all(np.abs(norms - 1) < 1e-2), (path, norms.min(), norms.max())
    meta = pq.read_metadata(path).metadata
    assert json.loads(meta[b"hevpr.encoder"])["weights_sha256"] == manifest["encoder"]["weights_sha256"], path
    if s["kind"] == "place":
        geo = json.loads(meta[b"geo"])
        col = geo["columns"][geo["primary_column"]]
        assert geo["version"] == "1.1.0" and col["encoding"] == "WKB" and col["geometry_types"] == ["Polygon"], geo
        assert col["crs"]["id"] == {"authority": "EPSG", "code": manifest["epsg"]}, col["crs"].get("id")
        level = manifest["levels"][s["level"]]
        assert set(t.column("level").to_pylist()) == {s["level"]}
        assert set(t.column("footprint_m").to_pylist()) == {level["footprint_m"]}
        tiles[s["level"]] = tiles.get(s["level"], 0) + t.num_rows
        # The WKB ring's first corner is the tile's north-west corner.
        wkb = t.column("geometry")[0].as_py()
        x0, y0 = np.frombuffer(wkb[13:29], dtype="<f8")
        h = level["footprint_m"] / 2
        assert abs(x0 - (t.column("x")[0].as_py() - h)) < 1e-6 and abs(y0 - (t.column("y")[0].as_py() + h)) < 1e-6
for level in info["levels"]:
    assert tiles.get(level["index"], 0) == level["tiles"], level
print(f"pyarrow agrees with hevpr info: {len(manifest['shards'])} shards, {sum(tiles.values())} tiles, "
      f"{info['total_bytes']} bytes")
