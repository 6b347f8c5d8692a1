#!/usr/bin/env bash
# kill -9 at every file-system step of a build and of an update, each checked byte for byte against an
# uninterrupted run: strace kills hevpr at the Nth call of rename, unlink, mkdir and fsync (every N
# until the run gets through), then the same command is run again and the whole database folder must
# equal the clean one. Then the cost of a shard's full checksum against the footer check every load
# does. Needs strace (apt-get install strace) and a release build; prints the counts
# benches/README.md quotes. About 2 minutes on 2 cores.
set -euo pipefail
cd "$(dirname "$0")/.."
command -v strace >/dev/null || { echo "needs strace (apt-get install strace)" >&2; exit 1; }
cargo build --release --quiet
H="$PWD/target/release/hevpr"
W=$(mktemp -d)
trap 'rm -rf "$W"' EXIT
cd "$W"
"$H" weights import --backbone "$OLDPWD/tests/fixtures/encoder/tiny_meta.pth" --heads 4 --image-size 112 \
  --seed 0 --out tiny.safetensors >/dev/null
# The sample's 400-600 m levels (4 levels, 4 shards a level at most) with the tiny encoder.
sed -e "s#../samples/#$OLDPWD/samples/#" -e "s#weights = \"default\"#weights = \"$W/tiny.safetensors\"#" \
  -e "s/min_height_m = 100/min_height_m = 400/" -e "s/samples_per_level = 60/samples_per_level = 5/" \
  "$OLDPWD/recipes/sample.toml" > r.toml
gdal_translate -q -srcwin 100 100 80 80 -scale 0 255 255 0 "$OLDPWD/samples/haiti_rgbn_5m.tif" patch.tif
rm -f "$OLDPWD/samples/haiti_rgbn_5m.tif.aux.xml"

sums() { (cd "$1" && find . | LC_ALL=C sort | while read -r f; do
  if [ -d "$f" ]; then echo "$f/"; else echo "$f $(sha256sum < "$f" | cut -c1-64)"; fi; done); }

# The clean results, made at the paths the killed runs use (the manifest records absolute paths).
"$H" build r.toml --out db -q >/dev/null
sums db > build.sum
cp -r db base
"$H" update db --imagery patch.tif -q >/dev/null
cp db/recipes/*.toml edited.toml
rm -rf db
cp -r base db
"$H" update db --recipe edited.toml -q >/dev/null
sums db > update.sum
rm -rf db

total=0
failed=0
for job in build update; do
  for call in rename unlinkat mkdir fsync; do
    n=1
    while :; do
      rm -rf db
      if [ "$job" = build ]; then cmd=(build r.toml --out db -q); else cp -r base db; cmd=(update db --recipe edited.toml -q); fi
      set +e
      strace -f -qq -o /dev/null -e trace="$call" -e inject="$call":signal=KILL:when=$n "$H" "${cmd[@]}" >/dev/null 2>&1
      rc=$?
      set -e
      [ $rc -eq 137 ] || break
      total=$((total + 1))
      if ! "$H" "${cmd[@]}" >/dev/null 2>err.txt || ! diff -q <(sums db) "$job.sum" >/dev/null; then
        failed=$((failed + 1))
        echo "FAILED: $job killed at $call #$n: $(head -1 err.txt)"
      fi
      n=$((n + 1))
    done
    echo "$job: $((n - 1)) kill points at $call"
  done
done
echo "kill -9: $total kill points, $failed not equal to the clean run after a rerun"

# A level's full checksum against the footer check: what each first load of a level does.
rm -rf db
"$H" build r.toml --out db -q >/dev/null
big=$(find db/place -name '*.parquet' -printf '%s %p\n' | sort -n | tail -1 | cut -d' ' -f2)
python3 - "$big" <<'EOF'
import hashlib, os, sys, time
p = sys.argv[1]
size = os.path.getsize(p)
t = time.perf_counter()
for _ in range(20):
    hashlib.sha256(open(p, "rb").read()).hexdigest()
dt = (time.perf_counter() - t) / 20
print(f"sha256 of a {size / 1e6:.2f} MB shard: {dt * 1e3:.2f} ms ({size / dt / 1e6:.0f} MB/s)")
EOF
t0=$(date +%s.%N); for i in $(seq 20); do "$H" info db >/dev/null; done; t1=$(date +%s.%N)
for i in $(seq 20); do "$H" info db --verify >/dev/null; done; t2=$(date +%s.%N)
python3 -c "print(f'hevpr info: {($t1-$t0)/20*1e3:.1f} ms; info --verify (every shard checksummed and read): {($t2-$t1)/20*1e3:.1f} ms; $(du -sb db/place db/height | awk '{s+=$1} END {print s}') shard bytes')"
[ $failed -eq 0 ]
