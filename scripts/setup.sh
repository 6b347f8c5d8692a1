#!/usr/bin/env bash
# Installs the system packages hevpr builds and tests with (Debian 12: GDAL 3.6 and PROJ 9.1 come with
# libgdal-dev; gdal-bin gives the tests an independent gdalwarp; curl talks to `hevpr serve` in
# scripts/sample.sh; DejaVu Sans labels the plots of `hevpr eval`). Safe to run again.
set -euo pipefail
need=()
for p in libgdal-dev gdal-bin pkg-config curl fonts-dejavu-core; do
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
