"""Builds a recipe in 3 parts through a real local Ray cluster (a head and one worker node, both on
127.0.0.1 only) with scripts/ray-build.py, gathering the parts on a shared path and through the object
store, and compares each database with a plain `hevpr build`: the same manifest but for the shard list,
the same tile ids and height samples, descriptors within f16 rounding.

    python tests/independent/check_ray.py HEVPR RECIPE WORKDIR
"""

import importlib.util
import json
import os
import secrets
import subprocess
import sys

import numpy as np
import pyarrow.parquet as pq

hevpr, recipe, work = sys.argv[1], sys.argv[2], sys.argv[3]
# Loopback only: Ray binds to 127.0.0.1 when it is told it runs a local cluster; a token guards it.
os.environ["RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"] = "0"
os.environ["RAY_USAGE_STATS_ENABLED"] = "0"
os.environ["RAY_AUTH_TOKEN_PATH"] = os.path.join(work, "ray-token")
with open(os.environ["RAY_AUTH_TOKEN_PATH"], "w") as f:
    f.write(secrets.token_hex(32))

import ray  # noqa: E402  (after the environment it reads)
from ray.cluster_utils import Cluster  # noqa: E402

spec = importlib.util.spec_from_file_location("ray_build", os.path.join(os.path.dirname(__file__), "../../scripts/ray-build.py"))
ray_build = importlib.util.module_from_spec(spec)
spec.loader.exec_module(ray_build)


def rows(db):
    m = json.load(open(os.path.join(db, "manifest.json")))
    out = {}
    for s in m["shards"]:
        t = pq.read_table(os.path.join(db, s["path"]))
        ids = t.column("tile_id" if s["kind"] == "place" else "sample_id").to_pylist()
        d = np.asarray(t.column("descriptor").combine_chunks().flatten().to_numpy(zero_copy_only=False), np.float32)
        for i, v in zip(ids, d.reshape(len(ids), -1)):
            out[i] = v
    return m, out


plain = os.path.join(work, "plain")
subprocess.run([hevpr, "build", recipe, "--out", plain, "-q"], check=True)
want_m, want = rows(plain)

cluster = Cluster(initialize_head=True, head_node_args={"num_cpus": 1, "include_dashboard": False})
try:
    cluster.add_node(num_cpus=1)
    cluster.wait_for_nodes()
    ray.init(address=cluster.address)
    nodes = {n["NodeManagerAddress"] for n in ray.nodes() if n["Alive"]}
    assert len(ray.nodes()) == 2 and nodes == {"127.0.0.1"}, ray.nodes()
    ray.shutdown()
    for gather in ("shared", "object-store"):
        db = os.path.join(work, f"ray-{gather}")
        parts = os.path.join(work, f"parts-{gather}")
        out = subprocess.run(
            [sys.executable, os.path.join(os.path.dirname(__file__), "../../scripts/ray-build.py"), recipe,
             "--parts", "3", "--parts-dir", parts, "--out", db, "--address", cluster.address,
             "--gather", gather, "--hevpr", hevpr],
            check=True, capture_output=True, text=True,
        ).stdout
        summary = json.loads(out)
        assert summary["nodes"] == 2, f"tasks ran on {summary['nodes']} node(s)"
        got_m, got = rows(db)
        strip = lambda m: {k: v for k, v in m.items() if k != "shards"}
        assert strip(got_m) == strip(want_m), gather
        assert sorted(got) == sorted(want), gather
        worst = max(float(np.abs(got[k] - want[k]).max()) for k in want)
        assert worst <= 1e-3, (gather, worst)
        print(f"ray {gather}: 3 parts on 2 nodes in {summary['parts_s']:.1f} s, assemble {summary['assemble']['summary']['total_s']:.2f} s; "
              f"{len(got)} rows equal the plain build (largest difference {worst:.1e})")
finally:
    cluster.shutdown()
