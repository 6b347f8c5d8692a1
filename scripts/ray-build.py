#!/usr/bin/env python3
"""Builds an hevpr database on a Ray cluster: one Ray task per part, each the engine-neutral command
`hevpr build RECIPE --part I/N --out PARTS/I`, with the resources and retries asked for; then, on the
driver, `hevpr assemble PARTS/1 ... PARTS/N --out DB`.

    python scripts/ray-build.py RECIPE --parts N --parts-dir PARTS --out DB
        [--address auto] [--num-cpus 1] [--num-gpus 0] [--retries 3] [--gather shared|object-store]
        [--hevpr PATH]

Every node needs the hevpr binary (--hevpr, default `hevpr` on PATH), the recipe, its imagery and its
weights at the same paths. `--gather shared` (the default) has each task write its part to PARTS/I, a
path every node and the driver see (NFS, a cluster file system, a mounted bucket). `--gather
object-store` has each task build in a local temporary folder and return the part as a tar through
Ray's object store, unpacked under PARTS on the driver. A part already complete is a no-op, so a rerun
after a failed run only does what is missing. Prints one JSON summary.
"""

import argparse
import io
import json
import os
import subprocess
import sys
import tarfile
import tempfile
import time

import ray


def run_part(hevpr, recipe, part, count, out, gather):
    """One part through `hevpr build --part`; a failure raises, so Ray retries it."""
    start = time.time()
    workdir = tempfile.mkdtemp(prefix="hevpr-part-") if gather == "object-store" else None
    target = os.path.join(workdir, "part") if workdir else out
    cmd = [hevpr, "build", recipe, "--part", f"{part}/{count}", "--out", target, "--json", "-q"]
    done = subprocess.run(cmd, capture_output=True, text=True)
    if done.returncode != 0:
        raise RuntimeError(f"part {part}/{count} on {os.uname().nodename}: {done.stderr.strip()}")
    result = {
        "part": part,
        "node": ray.get_runtime_context().get_node_id(),
        "seconds": time.time() - start,
        "summary": json.loads(done.stdout)["summary"],
    }
    if workdir:
        buf = io.BytesIO()
        with tarfile.open(fileobj=buf, mode="w") as tar:
            tar.add(target, arcname=".")
        subprocess.run(["rm", "-rf", workdir], check=True)
        result["tar"] = buf.getvalue()
    return result


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("recipe")
    ap.add_argument("--parts", type=int, required=True, help="N: how many parts (tasks)")
    ap.add_argument("--parts-dir", required=True, help="where the parts gather, PARTS/1 .. PARTS/N")
    ap.add_argument("--out", required=True, help="the database directory")
    ap.add_argument("--address", default="auto", help="the Ray cluster (ray.init's address)")
    ap.add_argument("--num-cpus", type=float, default=1, help="CPUs each task reserves")
    ap.add_argument("--num-gpus", type=float, default=0, help="GPUs each task reserves")
    ap.add_argument("--retries", type=int, default=3, help="how often a failed task is retried")
    ap.add_argument("--gather", choices=["shared", "object-store"], default="shared")
    ap.add_argument("--hevpr", default="hevpr", help="the hevpr binary on every node")
    a = ap.parse_args(argv)
    if a.parts < 1:
        ap.error("--parts must be 1 or more")
    recipe = os.path.abspath(a.recipe)
    parts_dir = os.path.abspath(a.parts_dir)
    os.makedirs(parts_dir, exist_ok=True)
    start = time.time()
    ray.init(address=a.address, log_to_driver=False)
    task = ray.remote(run_part).options(
        num_cpus=a.num_cpus,
        num_gpus=a.num_gpus,
        max_retries=a.retries,
        retry_exceptions=True,
        scheduling_strategy="SPREAD",
    )
    refs = [
        task.remote(a.hevpr, recipe, i, a.parts, os.path.join(parts_dir, str(i)), a.gather)
        for i in range(1, a.parts + 1)
    ]
    results = ray.get(refs)
    for r in results:
        tar = r.pop("tar", None)
        if tar is not None:
            dest = os.path.join(parts_dir, str(r["part"]))
            subprocess.run(["rm", "-rf", dest], check=True)
            with tarfile.open(fileobj=io.BytesIO(tar)) as t:
                t.extractall(dest, filter="data")
    build_s = time.time() - start
    dirs = [os.path.join(parts_dir, str(i)) for i in range(1, a.parts + 1)]
    done = subprocess.run([a.hevpr, "assemble", *dirs, "--out", a.out, "--json"], capture_output=True, text=True)
    if done.returncode != 0:
        sys.exit(done.stderr.strip())
    print(
        json.dumps(
            {
                "parts": results,
                "nodes": len({r["node"] for r in results}),
                "parts_s": build_s,
                "assemble": json.loads(done.stdout),
                "total_s": time.time() - start,
            },
            indent=2,
        )
    )


if __name__ == "__main__":
    main()
