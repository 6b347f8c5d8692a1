// The map page of `hevpr serve` in Debian's headless Chromium, against a real server on loopback over a
// real database (run.sh makes both). It checks that the page loads with no console error and no failed
// request, every request to the server's own origin; that the coverage toggle changes what is drawn; that
// one photo, then three, draw footprints whose screen rectangles are the API's boxes within 1 px (placed
// from the map tiles' own positions, not from the page's code); that a photo with a true position shows its
// error, hits framed green or red; that a dropped non-image shows the API's 415 message and a body over the
// server's limit its 413; and that the page looks
// like expected.png (HEVPR_UPDATE_SCREENSHOT=1 rewrites it).
import { test, before, after } from "node:test";
import assert from "node:assert/strict";
import { spawn } from "node:child_process";
import { readFileSync, writeFileSync, existsSync, readdirSync } from "node:fs";
import { createInterface } from "node:readline";
import path from "node:path";
import { fileURLToPath } from "node:url";
import { chromium } from "playwright-core";
import { PNG } from "pngjs";
import pixelmatch from "pixelmatch";

const here = path.dirname(fileURLToPath(import.meta.url));
const EXPECTED = path.join(here, "expected.png");
// The share of pixels a screenshot may differ by (fonts and JPEG decoding differ a little between builds).
const SCREENSHOT_TOLERANCE = 0.02;
const photosDir = process.env.HEVPR_PHOTOS;
const photos = readdirSync(photosDir).filter((n) => n.endsWith(".jpg")).sort().map((n) => path.join(photosDir, n));
const WITHIN_M = 100;

let server, base, browser;

before(async () => {
  const args = ["serve", process.env.HEVPR_DB, "--addr", "127.0.0.1:0", "--precision", "f32", "--max-body", "4MiB"];
  server = spawn(process.env.HEVPR, args, {
    stdio: ["ignore", "pipe", "inherit"],
  });
  base = await new Promise((resolve, reject) => {
    server.once("exit", (code) => reject(new Error(`hevpr serve exited with ${code}`)));
    createInterface({ input: server.stdout }).once("line", (line) => {
      const m = line.match(/http:\/\/[^\s)]+/);
      if (m) resolve(m[0]);
      else reject(new Error(`no address in ${JSON.stringify(line)}`));
    });
  });
  browser = await chromium.launch({
    executablePath: "/usr/bin/chromium",
    args: ["--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run", "--disable-background-networking",
      "--disable-component-update", "--disable-sync", "--font-render-hinting=none"],
  });
});

after(async () => {
  await browser?.close();
  server?.kill("SIGTERM");
});

async function openPage() {
  const context = await browser.newContext({ viewport: { width: 1000, height: 700 }, deviceScaleFactor: 1 });
  const page = await context.newPage();
  const log = { errors: [], failed: [], requests: [] };
  page.on("console", (m) => m.type() === "error" && log.errors.push(m.text()));
  page.on("pageerror", (e) => log.errors.push(String(e)));
  page.on("requestfailed", (r) => log.failed.push(`${r.url()}: ${r.failure()?.errorText}`));
  page.on("response", (r) => r.status() >= 400 && log.failed.push(`${r.url()}: ${r.status()}`));
  page.on("request", (r) => log.requests.push(r.url()));
  await page.goto(`${base}/`);
  await page.waitForSelector("body[data-ready=true]");
  await tilesLoaded(page);
  return { context, page, log };
}

function tilesLoaded(page) {
  return page.waitForFunction(() => {
    const tiles = [...document.querySelectorAll("img.leaflet-tile")];
    return tiles.length > 0 && tiles.every((t) => t.complete && t.classList.contains("leaflet-tile-loaded"));
  });
}

/// Uploads `files` through the page's file input and waits for their answers to be drawn; the page's
/// entries added, `[n, its answer as the page holds it]`.
async function upload(page, files) {
  const before = await page.evaluate(() => window.hevpr.answers.length);
  const images = files.filter((f) => !f.endsWith(".csv")).length;
  await page.setInputFiles("#files", files);
  await page.waitForFunction((n) => window.hevpr.answers.length === n, before + images);
  return page.evaluate((k) => window.hevpr.answers.slice(k).map((a) => [a.n, a.name, a.answer]), before);
}

/// The API's own answer to `photo` (what the page should draw), asked directly with the page's options.
async function apiAnswer(photo, query) {
  const res = await fetch(`${base}/v1/locate?top=5&refine=5${query}`, { method: "POST", body: readFileSync(photo) });
  assert.equal(res.status, 200);
  return res.json();
}

/// Ground metres to screen pixels, from a loaded map tile's position on screen and the tile matrix set
/// the server describes.
async function groundToScreen(page, tms) {
  const t = await page.evaluate(() => {
    const img = document.querySelector("img.leaflet-tile-loaded");
    const r = img.getBoundingClientRect();
    const m = img.src.match(/tiles\/native\/(\d+)\/(\d+)\/(\d+)/);
    return { left: r.left, top: r.top, width: r.width, z: +m[1], x: +m[2], y: +m[3] };
  });
  const side = tms.zoom0_side_m / 2 ** t.z;
  const scale = t.width / side;
  const [x0, y0] = [tms.origin_m[0] + t.x * side, tms.origin_m[1] - t.y * side];
  return (x, y) => [t.left + (x - x0) * scale, t.top + (y0 - y) * scale];
}

/// Each hit of answer `n` is drawn as the API's box, within 1 px.
async function checkBoxes(page, tms, n, answer) {
  const toScreen = await groundToScreen(page, tms);
  assert.ok(answer.hits.length > 0, "the answer has hits");
  for (const [i, h] of answer.hits.entries()) {
    const [w, s, e, north] = h.footprint.bbox;
    const [left, top] = toScreen(w, north);
    const [right, bottom] = toScreen(e, s);
    // The path's geometry on screen (its stroke left out).
    const box = await page.locator(`path.hevpr-photo-${n}.hevpr-rank-${i + 1}`).evaluate((el) => {
      const b = el.getBBox();
      const m = el.getScreenCTM();
      return { x: m.a * b.x + m.e, y: m.d * b.y + m.f, width: m.a * b.width, height: m.d * b.height };
    });
    assert.ok(box, `photo ${n} hit ${i + 1} is drawn`);
    const off = Math.max(Math.abs(box.x - left), Math.abs(box.y - top), Math.abs(box.x + box.width - right),
      Math.abs(box.y + box.height - bottom));
    assert.ok(off <= 1, `photo ${n} hit ${i + 1}: drawn ${JSON.stringify(box)}, the API's box at ` +
      `${[left, top, right, bottom].map((v) => v.toFixed(1))}: ${off.toFixed(2)} px off`);
  }
}

test("the page draws coverage and answers from its own server alone, as the API says", { timeout: 90_000 }, async () => {
  const { context, page, log } = await openPage();
  const tms = (await (await fetch(`${base}/v1/map/info`)).json()).tileMatrixSets.native;
  const coverage = await (await fetch(`${base}/v1/map/coverage`)).json();

  // The coverage toggle: a level's tiles are drawn when its layer is on, and gone when it is off.
  const level = coverage.levels[0];
  const label = page.locator(".leaflet-control-layers-overlays label", { hasText: `: ${level.tiles} tiles` }).first();
  const drawnTiles = () => page.locator(`path.hevpr-level-${level.level}`).count();
  assert.equal(await drawnTiles(), 0);
  await label.locator("input").check();
  assert.equal(await drawnTiles(), level.tiles);
  await label.locator("input").uncheck();
  assert.equal(await drawnTiles(), 0);

  // One photo, then three (with their queries.csv): each hit's box where the API puts it.
  const [[n1]] = await upload(page, [photos[0]]);
  assert.equal(n1, 1);
  const one = await apiAnswer(photos[0], "");
  await checkBoxes(page, tms, 1, one);
  assert.ok(await page.locator("path.hevpr-footprint.hevpr-photo-1").count() === 1, "the photo's footprint is drawn");

  // The photo carries its GPS position: the page shows the error, and frames each hit by the threshold.
  assert.ok(one.truth && one.truth.inside_area, "the simulated photo is geotagged inside the area");
  const said = await page.locator('li[data-photo="1"] .error-m').textContent();
  assert.ok(said.includes(`${one.truth.error_m.toFixed(1)} m from the true position`), said);
  for (const [i, e] of one.truth.hit_errors_m.entries()) {
    const stroke = await page.locator(`path.hevpr-photo-1.hevpr-rank-${i + 1}`).getAttribute("stroke");
    assert.equal(stroke, e <= WITHIN_M ? "#17803d" : "#b3261e", `hit ${i + 1} at ${e.toFixed(0)} m`);
  }

  // Hovering the list lights the answer's shapes, and hovering a shape lights its list entry.
  const width = () => page.locator("path.hevpr-photo-1.hevpr-rank-1").getAttribute("stroke-width");
  const before = Number(await width());
  await page.locator('li[data-photo="1"]').hover();
  assert.ok(Number(await width()) > before, "the list lights the map");
  await page.mouse.move(990, 690);
  assert.equal(Number(await width()), before);

  await tilesLoaded(page);
  const shot = PNG.sync.read(await page.screenshot());
  if (process.env.HEVPR_UPDATE_SCREENSHOT === "1" || !existsSync(EXPECTED)) {
    writeFileSync(EXPECTED, PNG.sync.write(shot));
    console.log(`wrote ${EXPECTED}`);
  } else {
    const want = PNG.sync.read(readFileSync(EXPECTED));
    assert.deepEqual([shot.width, shot.height], [want.width, want.height]);
    const diff = pixelmatch(shot.data, want.data, null, shot.width, shot.height, { threshold: 0.2 });
    const share = diff / (shot.width * shot.height);
    assert.ok(share <= SCREENSHOT_TOLERANCE, `the screenshot differs from expected.png in ${(share * 100).toFixed(2)}% of pixels`);
  }

  // Three more, with their queries.csv: the true positions are the CSV's, sent with each request.
  const csv = path.join(photosDir, "queries.csv");
  const rows = readFileSync(csv, "utf8").trim().split("\n").map((l) => l.split(","));
  const [image, x, y] = ["image", "x", "y"].map((c) => rows[0].indexOf(c));
  const three = await upload(page, [...photos.slice(0, 3), csv]);
  assert.equal(three.length, 3);
  for (const [n, name, shown] of three) {
    const row = rows.find((r) => r[image] === name);
    const sent = await apiAnswer(path.join(photosDir, name), `&truth_x=${row[x]}&truth_y=${row[y]}`);
    assert.ok(shown.truth.source.includes("request"), `photo ${n}'s truth is the CSV's: ${shown.truth.source}`);
    assert.deepEqual(shown.truth.hit_errors_m, sent.truth.hit_errors_m);
    await checkBoxes(page, tms, n, sent);
  }
  assert.equal(await page.locator("#answers > li").count(), 4);

  assert.deepEqual(log.errors, [], "no console error");
  assert.deepEqual(log.failed, [], "no failed request");
  const foreign = log.requests.filter((u) => !u.startsWith(`${base}/`));
  assert.deepEqual(foreign, [], "every request goes to the server");
  await context.close();
});

test("the API's errors show in the page: 415 for a dropped non-image, 413 for a body too large", { timeout: 30_000 }, async () => {
  const { context, page } = await openPage();
  const api = await fetch(`${base}/v1/locate`, { method: "POST", body: readFileSync(process.env.HEVPR_TEXT) });
  assert.equal(api.status, 415);
  const message = (await api.json()).error.message;
  // Dropped on the map, as a user would.
  const text = readFileSync(process.env.HEVPR_TEXT, "utf8");
  const drop = await page.evaluateHandle((t) => {
    const d = new DataTransfer();
    d.items.add(new File([t], "notes.txt", { type: "text/plain" }));
    return d;
  }, text);
  await page.dispatchEvent("#map", "drop", { dataTransfer: drop });
  const shown = page.locator("#errors p", { hasText: "415" });
  await shown.waitFor();
  assert.ok((await shown.textContent()).includes(message), `${await shown.textContent()} shows ${message}`);
  // Over the server's --max-body (4 MiB here).
  await page.setInputFiles("#files", { name: "big.jpg", mimeType: "image/jpeg", buffer: Buffer.alloc(5 << 20, 7) });
  const big = page.locator("#errors p", { hasText: "413" });
  await big.waitFor();
  assert.ok((await big.textContent()).includes("over the server's size limit"), await big.textContent());
  assert.equal(await page.locator("#answers > li").count(), 0);
  await context.close();
});
