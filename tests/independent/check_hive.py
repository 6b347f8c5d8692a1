"""Opens an hevpr database's folders with three Hive-aware readers at their default settings (pyarrow.dataset,
DuckDB, DataFusion) and checks what they see against the manifest: every place row once, the folder key
`centre_m` next to the in-file `level` column, and the height shards. The database must hold one snapshot's
files (a fresh build, or after `hevpr gc --keep 1`): a folder reader sees every file in it.

    python tests/independent/check_hive.py DB
"""

import json
import os
import sys

import datafusion
import duckdb
import pyarrow.dataset as ds

db = sys.argv[1]
manifest = json.load(open(os.path.join(db, "manifest.json")))
levels = {l["index"]: l["centre_m"] for l in manifest["levels"]}
want = {}
for s in manifest["shards"]:
    if s["kind"] == "place":
        c = int(round(levels[s["level"]]))
        want[c] = want.get(c, 0) + s["rows"]
height_rows = sum(s["rows"] for s in manifest["shards"] if s["kind"] == "height")
place_dir = os.path.join(db, "place")

# pyarrow.dataset with Hive partitioning.
t = ds.dataset(place_dir, format="parquet", partitioning="hive").to_table(columns=["centre_m", "level", "height_m"])
got = {}
for c, lv, h in zip(*(t.column(n).to_pylist() for n in ("centre_m", "level", "height_m"))):
    assert abs(h - c) < 1e-6 and abs(levels[lv] - c) < 1e-6, (c, lv, h)
    got[c] = got.get(c, 0) + 1
assert got == want, ("pyarrow.dataset", got, want)

# DuckDB, hive_partitioning on.
con = duckdb.connect()
rows = con.execute(
    f"SELECT centre_m, count(*), min(level), max(level) FROM read_parquet('{place_dir}/*/*.parquet', hive_partitioning = true) GROUP BY centre_m"
).fetchall()
assert {int(c): n for c, n, _, _ in rows} == want, ("duckdb", rows, want)
assert all(a == b for _, _, a, b in rows), rows
n = con.execute(f"SELECT count(*) FROM read_parquet('{db}/height/*.parquet')").fetchone()[0]
assert n == height_rows, ("duckdb height", n, height_rows)

# DataFusion: CREATE EXTERNAL TABLE over the folder, its defaults inferring the partition.
ctx = datafusion.SessionContext()
ctx.sql(f"CREATE EXTERNAL TABLE place STORED AS PARQUET LOCATION '{place_dir}/'").collect()
ctx.sql(f"CREATE EXTERNAL TABLE height STORED AS PARQUET LOCATION '{db}/height/'").collect()
batches = ctx.sql("SELECT CAST(centre_m AS BIGINT) AS c, count(*) AS n, min(level) AS a, max(level) AS b FROM place GROUP BY centre_m").collect()
got = {}
for b in batches:
    d = b.to_pydict()
    for c, n, lo, hi in zip(d["c"], d["n"], d["a"], d["b"]):
        assert lo == hi, (c, lo, hi)
        got[int(c)] = n
assert got == want, ("datafusion", got, want)
n = ctx.sql("SELECT count(*) AS n FROM height").collect()[0].to_pydict()["n"][0]
assert n == height_rows, ("datafusion height", n, height_rows)
print(f"{db}: pyarrow.dataset, DuckDB and DataFusion read {sum(want.values())} place rows in {len(want)} levels and {height_rows} height rows")
