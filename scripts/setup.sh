#!/usr/bin/env bash
# Installs the system packages hevpr builds and tests with (Debian 12: GDAL 3.6 and PROJ 9.1 come with
# libgdal-dev; gdal-bin gives the tests an independent gdalwarp; curl talks to `hevpr serve` in
# scripts/sample.sh; DejaVu Sans labels the plots of `hevpr eval` and the map page's screenshot; Chromium
# and Node.js's npm run the map page's browser test, tests/ui, whose npm packages are pinned in its
# package-lock.json; libxml2-utils's xmllint checks track.gpx against GPX 1.1), and Intel MKL from PyPI into
# build/venv-mkl for the bf16 encoder (`--precision`; hevpr opens it at run time from $HEVPR_MKL, so a
# build needs none of it). Safe to run again.
set -euo pipefail
need=()
for p in libgdal-dev gdal-bin pkg-config curl fonts-dejavu-core python3-venv chromium libxml2-utils; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || need+=("$p")
done
if [ ${#need[@]} -gt 0 ]; then
  SUDO=""
  [ "$(id -u)" = 0 ] || SUDO="sudo"
  export DEBIAN_FRONTEND=noninteractive
  $SUDO apt-get update -qq
  $SUDO apt-get install -y -qq --no-install-recommends "${need[@]}" >/dev/null
fi
# The test script checks formatting and lints; the toolchain normally ships both.
if ! cargo clippy --version >/dev/null 2>&1 || ! cargo fmt --version >/dev/null 2>&1; then
  rustup component add clippy rustfmt
fi
# The browser test's driver (playwright-core) and screenshot comparison (pngjs, pixelmatch), as locked;
# installed again when the lockfile changes. Node.js is the machine's, else Debian's.
if ! command -v npm >/dev/null; then
  SUDO=""
  [ "$(id -u)" = 0 ] || SUDO="sudo"
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq --no-install-recommends nodejs npm >/dev/null
fi
ui=$(dirname "$0")/../tests/ui
if ! cmp -s "$ui/package-lock.json" "$ui/node_modules/.hevpr-installed-lock.json"; then
  (cd "$ui" && npm ci --no-audit --no-fund --silent && cp package-lock.json node_modules/.hevpr-installed-lock.json)
fi
# MKL 2026.2 has cblas_gemm_bf16bf16f32 on AMX and AVX512-BF16 (and emulates it elsewhere).
cd "$(dirname "$0")/.."
mkl=build/venv-mkl
if [ ! -e "$mkl/lib/libmkl_rt.so.3" ]; then
  rm -rf "$mkl"
  python3 -m venv "$mkl"
  "$mkl/bin/pip" install -q mkl==2026.2.2
fi
