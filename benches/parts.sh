#!/usr/bin/env bash
# Partitioned builds of the sample (recipes/sample.toml, default model) on this one machine, one after
# another: a single build, then 1, 2 and 4 parts each followed by `hevpr assemble`, every database
# compared with the single build's manifest; then 3 parts through a local Ray cluster (two nodes of one
# CPU each on 127.0.0.1) with scripts/ray-build.py, for its overhead. Prints one line per run. About 20
# minutes on 2 cores. Needs models/default.safetensors (scripts/default-model.sh) and, for Ray, the
# venv tests/independent/run.sh makes (build/venv-independent with ray).
set -euo pipefail
cd "$(dirname "$0")/.."
cargo build --release --quiet
H="$PWD/target/release/hevpr"
W=$(mktemp -d)
trap 'rm -rf "$W"' EXIT
sed -e "s#\.\./samples/#$PWD/samples/#" -e "s#weights = \"default\"#weights = \"$PWD/models/default.safetensors\"#" \
  recipes/sample.toml > "$W/r.toml"
secs() { python3 -c "import time; print(f'{time.time() - $1:.1f}')"; }
same() { python3 - "$1" "$2" <<'EOF'
import json, sys
a, b = (json.load(open(f"{d}/manifest.json")) for d in sys.argv[1:])
strip = lambda m: {k: v for k, v in m.items() if k not in ("shards",)}
names = lambda m: sorted(s["path"] for s in m["shards"])
print("manifest equal" if strip(a) == strip(b) else "MANIFEST DIFFERS",
      "; shard files identical" if names(a) == names(b) else "; some shards differ in bytes (f16 rounding)")
EOF
}
t=$(date +%s.%N); "$H" build "$W/r.toml" --out "$W/single" -q >/dev/null; echo "single build: $(secs "$t") s"
for n in 1 2 4; do
  t=$(date +%s.%N)
  for i in $(seq "$n"); do "$H" build "$W/r.toml" --part "$i/$n" --out "$W/p$n/$i" -q >/dev/null; done
  tp=$(secs "$t")
  t=$(date +%s.%N)
  "$H" assemble $(for i in $(seq "$n"); do echo "$W/p$n/$i"; done) --out "$W/db$n" >/dev/null
  echo "$n part(s): parts $tp s one after another, assemble $(secs "$t") s; $(same "$W/db$n" "$W/single")"
done
venv=build/venv-independent
if "$venv/bin/python" -c "import ray" 2>/dev/null; then
  export RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0 RAY_USAGE_STATS_ENABLED=0 RAY_AUTH_TOKEN_PATH="$W/token"
  python3 -c "import secrets; print(secrets.token_hex(32))" > "$W/token"
  "$venv/bin/python" - "$H" "$W" <<'EOF'
import json, subprocess, sys, time
from ray.cluster_utils import Cluster
hevpr, w = sys.argv[1], sys.argv[2]
c = Cluster(initialize_head=True, head_node_args={"num_cpus": 1, "include_dashboard": False})
try:
    c.add_node(num_cpus=1)
    c.wait_for_nodes()
    t = time.time()
    out = subprocess.run([sys.executable, "scripts/ray-build.py", f"{w}/r.toml", "--parts", "3", "--parts-dir", f"{w}/ray",
                          "--out", f"{w}/dbray", "--address", c.address, "--hevpr", hevpr], check=True, capture_output=True, text=True).stdout
    s = json.loads(out)
    print(f"ray, 3 parts on 2 one-CPU nodes: {time.time() - t:.1f} s in all (parts {s['parts_s']:.1f} s, each "
          + ", ".join(f"{p['seconds']:.1f}" for p in s["parts"]) + f" s; assemble {s['assemble']['summary']['total_s']:.2f} s)")
finally:
    c.shutdown()
EOF
  echo "ray database: $(same "$W/dbray" "$W/single")"
else
  echo "ray: not installed in $venv (bash tests/independent/run.sh installs it); skipped"
fi
