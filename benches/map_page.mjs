// The map page's speed on loopback, against `hevpr serve DB` (default build/sample-db; `bash
// scripts/sample.sh` makes it): each map tile rendered once (an LRU miss) and again (a hit), every tile of
// both tile matrix sets over the map, timed from request to last byte; beside them, the peer: the gdalwarp
// program cutting the same native tiles from the same COG (a process per tile, as a script would). Then the
// page's first paint and the bytes it transfers before its first map tile, in Debian's headless Chromium
// with a cold cache, five loads. Run: node benches/map_page.mjs [DB] (after scripts/setup.sh).
import { spawn, execFileSync } from "node:child_process";
import { readFileSync, mkdtempSync } from "node:fs";
import { createInterface } from "node:readline";
import { tmpdir, cpus } from "node:os";
import path from "node:path";
import { fileURLToPath } from "node:url";

const root = path.join(path.dirname(fileURLToPath(import.meta.url)), "..");
const { chromium } = await import(path.join(root, "tests/ui/node_modules/playwright-core/index.mjs"));
const db = process.argv[2] ?? path.join(root, "build/sample-db");
const hevpr = process.env.HEVPR ?? path.join(root, "target/release/hevpr");

const server = spawn(hevpr, ["serve", db, "--addr", "127.0.0.1:0"], { stdio: ["ignore", "pipe", "inherit"] });
const base = await new Promise((resolve) =>
  createInterface({ input: server.stdout }).once("line", (l) => resolve(l.match(/http:\/\/[^\s)]+/)[0])));
const q = (xs, p) => {
  const s = [...xs].sort((a, b) => a - b);
  return s[Math.min(s.length - 1, Math.floor(p * s.length))];
};
const summary = (xs) => `n ${xs.length}, median ${q(xs, 0.5).toFixed(2)} ms, p95 ${q(xs, 0.95).toFixed(2)} ms, ` +
  `max ${Math.max(...xs).toFixed(2)} ms`;

const info = await (await fetch(`${base}/v1/map/info`)).json();
const cpu = readFileSync("/proc/cpuinfo", "utf8").match(/model name\s*:\s*(.*)/)[1];
console.log(`${cpu}, ${cpus().length} cores; ${db}: ${info.from}, ${info.gsd_m} m a pixel`);

// Every tile of a set that reaches the map, zoom 0 to the deepest.
function tilesOf(id) {
  const t = info.tileMatrixSets[id];
  const [w, s, e, n] = id === "native" ? info.extent_m : (() => {
    const R = 6378137, [lw, ls, le, ln] = info.bounds;
    const y = (lat) => Math.log(Math.tan(Math.PI / 4 + (lat * Math.PI) / 360)) * R;
    return [(lw * Math.PI * R) / 180, y(ls), (le * Math.PI * R) / 180, y(ln)];
  })();
  const out = [];
  for (let z = id === "native" ? 0 : t.native_zoom - 3; z <= t.maxzoom; z++) {
    const side = t.zoom0_side_m / 2 ** z;
    const col = (x) => Math.floor((x - t.origin_m[0]) / side);
    const row = (y) => Math.floor((t.origin_m[1] - y) / side);
    for (let x = col(w); x <= col(e - 1e-6); x++) for (let y = row(n); y <= row(s + 1e-6); y++) out.push([id, z, x, y]);
  }
  return out;
}

async function time(url) {
  const t0 = performance.now();
  const res = await fetch(url);
  await res.arrayBuffer();
  if (res.status !== 200) throw new Error(`${url}: ${res.status}`);
  return performance.now() - t0;
}

for (const id of ["native", "WebMercatorQuad"]) {
  const tiles = tilesOf(id);
  const urls = tiles.map(([i, z, x, y]) => `${base}/v1/map/tiles/${i}/${z}/${x}/${y}`);
  const miss = [], hit = [];
  for (const u of urls) miss.push(await time(u));
  for (const u of urls) hit.push(await time(u));
  console.log(`${id} tiles, LRU miss: ${summary(miss)}`);
  console.log(`${id} tiles, LRU hit:  ${summary(hit)}`);
}

// The peer: gdalwarp cutting native tiles of the deepest native zoom from the same COG.
const manifest = JSON.parse(readFileSync(path.join(db, "manifest.json"), "utf8"));
const t = info.tileMatrixSets.native;
const cog = path.join(db, manifest.map.path);
const out = path.join(mkdtempSync(path.join(tmpdir(), "hevpr-bench-")), "tile.tif");
const peer = [], ours = [];
for (const [, z, x, y] of tilesOf("native").filter(([, z]) => z === t.native_zoom)) {
  const side = t.zoom0_side_m / 2 ** z;
  const [w, n] = [t.origin_m[0] + x * side, t.origin_m[1] - y * side];
  const t0 = performance.now();
  execFileSync("gdalwarp", ["-q", "-overwrite", "-r", "bilinear", "-dstalpha", "-ts", "256", "256", "-te", w, n - side,
    w + side, n, cog, out].map(String));
  peer.push(performance.now() - t0);
  // A fresh render of the same tile: its PNG form was never asked for above.
  ours.push(await time(`${base}/v1/map/tiles/native/${z}/${x}/${y}.png`));
}
console.log(`native zoom ${t.native_zoom}, gdalwarp per tile: ${summary(peer)}`);
console.log(`native zoom ${t.native_zoom}, hevpr (miss, PNG): ${summary(ours)}; median ratio ` +
  `${(q(peer, 0.5) / q(ours, 0.5)).toFixed(1)}x faster than gdalwarp`);

// First paint and bytes before the first map tile, cold cache.
const browser = await chromium.launch({
  executablePath: "/usr/bin/chromium",
  args: ["--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run", "--disable-background-networking",
    "--disable-component-update", "--disable-sync"],
});
const paints = [], bytes = [];
for (let i = 0; i < 5; i++) {
  const context = await browser.newContext({ viewport: { width: 1280, height: 800 } });
  const page = await context.newPage();
  const received = [];
  let firstTile = null;
  const cdp = await context.newCDPSession(page);
  await cdp.send("Network.enable");
  await cdp.send("Network.setCacheDisabled", { cacheDisabled: true });
  cdp.on("Network.requestWillBeSent", (e) => {
    if (firstTile === null && e.request.url.includes("/v1/map/tiles/")) firstTile = e.timestamp;
  });
  cdp.on("Network.loadingFinished", (e) => received.push([e.timestamp, e.encodedDataLength]));
  await page.goto(`${base}/`, { waitUntil: "networkidle" });
  const fcp = await page.evaluate(() => performance.getEntriesByName("first-contentful-paint")[0]?.startTime);
  paints.push(fcp);
  bytes.push(received.filter(([ts]) => firstTile === null || ts <= firstTile).reduce((s, [, b]) => s + b, 0));
  await context.close();
}
await browser.close();
console.log(`page first contentful paint: ${summary(paints)}`);
console.log(`bytes before the first map tile: median ${(q(bytes, 0.5) / 1024).toFixed(1)} KiB, max ` +
  `${(Math.max(...bytes) / 1024).toFixed(1)} KiB`);
server.kill("SIGTERM");
