#!/usr/bin/env bash
# Photos of any heading on the sample database (default model): place R@1 within 100 m, full search, for
# the same 100 simulated queries north-up, with their heading known, and with it unknown at R = 1, 4
# and 8 rotations; encode time per query from each report. Needs `bash scripts/sample.sh` first. Then
# the alternative of stored rotated tiles on the same queries (benches/rotated_tiles.rs).
set -euo pipefail
cd "$(dirname "$0")/.."
bin=${CARGO_TARGET_DIR:-target}/release/hevpr
work=${WORK:-$(mktemp -d)}
db=build/sample-db
$bin synth-queries recipes/sample.toml --heights 150,250,350,450,550 --count 100 --seed 11 --max-yaw-deg 0 --out "$work/north" > /dev/null
$bin synth-queries recipes/sample.toml --heights 150,250,350,450,550 --count 100 --seed 11 --out "$work/any" > /dev/null
run() { $bin eval $db "$1/queries.csv" --out "$2" -q --ks 5 "${@:3}" > /dev/null; }
run "$work/north" "$work/r-north" --heading known
run "$work/any" "$work/r-known" --heading known
for r in 1 4 8; do run "$work/any" "$work/r-unknown$r" --heading unknown --rotations $r; done
python3 - "$work" <<'PY'
import json, sys
w = sys.argv[1]
rows = [("north-up photos", "r-north"), ("any heading, heading known", "r-known"),
        ("any heading, unknown, R=1", "r-unknown1"), ("any heading, unknown, R=4", "r-unknown4"),
        ("any heading, unknown, R=8", "r-unknown8")]
north = None
for label, d in rows:
    r = json.load(open(f"{w}/{d}/report.json"))
    h = r["height"]
    for m in r["modes"]:
        r1 = m["place_recall"]["100"][0]
        north = r1 if north is None else north
        err = m["heading_error_deg_mean"]
        print(f"{label:28} {m['name']:10} R@1 100 m {100 * r1:5.1f}%  ({r1 / north:.2f} of north-up)  "
              f"encode p50 {m['latency_ms']['encode']['p50']:6.0f} ms/query  memory {100 * m['memory_usage']:5.1f}%"
              + (f"  heading error {err:.0f} deg" if err is not None else "") + f"  height R@1 50 m {100*h['recall']['50'][0]:.0f}%")
PY
cargo bench --bench rotated_tiles -- "$work/any/queries.csv" 2>/dev/null | grep -v "^$"
