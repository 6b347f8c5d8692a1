#!/usr/bin/env bash
# End-to-end /v1/locate latency under wrk on loopback, at concurrency 1 and 8, on the sample database with
# the default model, a fresh server per run; then where the time went, from that server's /metrics. Needs
# `bash scripts/sample.sh` first and wrk (apt-get install wrk). DURATION (seconds per run) defaults to 30.
set -euo pipefail
cd "$(dirname "$0")/.."
bin=${CARGO_TARGET_DIR:-target}/release/hevpr
db=build/sample-db
img=build/sample-tiles/centre_m=275/h0275-r0002-c0003.png
duration=${DURATION:-30}
log=$(mktemp)
pid=
trap '[ -n "$pid" ] && kill $pid 2>/dev/null; rm -f "$log"' EXIT
echo "image $img ($(stat -c %s $img) bytes), $(nproc) cores, ${duration} s per run"
for c in 1 8; do
  $bin serve $db --addr 127.0.0.1:0 > "$log" 2>&1 &
  pid=$!
  for _ in $(seq 100); do grep -q listening "$log" && break; sleep 0.1; done
  url=$(grep -o 'http://[0-9.:]*' "$log")
  echo -n "concurrency $c: "
  HEVPR_BODY=$img wrk -t1 -c$c -d${duration}s --timeout 60s -s benches/locate.lua "$url/v1/locate?heights_top=5&top=5&rotations=1" | tail -1
  curl -s "$url/metrics" | awk '
    /^hevpr_locate_stage_seconds_sum/ { match($0, /stage="[a-z]+"/); s = substr($0, RSTART + 7, RLENGTH - 8); sum[s] = $2 }
    /^hevpr_locate_stage_seconds_count/ { match($0, /stage="[a-z]+"/); s = substr($0, RSTART + 7, RLENGTH - 8); n[s] = $2 }
    /^hevpr_encoder_batch_size_(sum|count)/ { b[$1] = $2 }
    END {
      printf "  mean per query (ms):"
      split("decode queue encode height place total", order, " ")
      for (i = 1; i <= 6; i++) { k = order[i]; if (n[k] > 0) printf " %s %.2f", k, 1000 * sum[k] / n[k] }
      printf "; mean encoder batch %.2f\n", b["hevpr_encoder_batch_size_sum"] / b["hevpr_encoder_batch_size_count"]
    }'
  kill -TERM $pid; wait $pid || true; pid=
done
