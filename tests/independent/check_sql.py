"""Checks `hevpr sql` against independent readers on a database of one snapshot: the top 10 of a photo's
place descriptor by `hevpr_ip`, recomputed with pyarrow and numpy from the manifest's shards, and the same
ranking by README's datafusion-cli statements (run through DataFusion's Python bindings, the same engine
and SQL dialect), which rank by DataFusion's own `array_distance`.

    python tests/independent/check_sql.py HEVPR DB Q.parquet
"""

import json
import os
import subprocess
import sys

import datafusion
import numpy as np
import pyarrow.parquet as pq

hevpr, db, q = sys.argv[1:4]
manifest = json.load(open(os.path.join(db, "manifest.json")))

query = pq.read_table(q).column("place").to_pylist()[0]
query = np.asarray(query, dtype=np.float64)
ids, rows = [], []
for s in manifest["shards"]:
    if s["kind"] != "place":
        continue
    t = pq.read_table(os.path.join(db, s["path"]), columns=["tile_id", "descriptor"])
    ids += t.column("tile_id").to_pylist()
    d = t.column("descriptor").combine_chunks()
    rows.append(d.values.to_numpy(zero_copy_only=False).astype(np.float64).reshape(len(d), -1))
scores = np.concatenate(rows) @ query
order = sorted(range(len(ids)), key=lambda i: (-scores[i], ids[i]))[:10]
want = [(ids[i], scores[i]) for i in order]

statement = (
    "SELECT p.tile_id, hevpr_ip(p.descriptor, q.place) AS score FROM place p CROSS JOIN q "
    "ORDER BY score DESC, p.tile_id LIMIT 10"
)
out = subprocess.run([hevpr, "sql", db, "--table", f"q={q}", statement, "--json"], check=True, capture_output=True)
got = [(r["tile_id"], r["score"]) for r in json.loads(out.stdout)]
assert [g[0] for g in got] == [w[0] for w in want], ("hevpr_ip against numpy", got, want)
assert all(abs(g[1] - w[1]) < 1e-4 for g, w in zip(got, want)), (got, want)

# README's datafusion-cli statements.
ctx = datafusion.SessionContext()
ctx.sql(f"CREATE EXTERNAL TABLE place STORED AS PARQUET LOCATION '{db}/place/'").collect()
ctx.sql(f"CREATE EXTERNAL TABLE height STORED AS PARQUET LOCATION '{db}/height/'").collect()
ctx.sql(f"CREATE EXTERNAL TABLE q STORED AS PARQUET LOCATION '{q}'").collect()
batches = ctx.sql(
    "SELECT p.tile_id, p.centre_m FROM place p CROSS JOIN q ORDER BY array_distance(p.descriptor, q.place) LIMIT 10"
).collect()
by_distance = [t for b in batches for t in b.to_pydict()["tile_id"]]
assert by_distance == [w[0] for w in want], ("array_distance in DataFusion", by_distance, want)
print(f"{db}: hevpr sql's top 10 by hevpr_ip equals numpy's and DataFusion's array_distance ranking")
