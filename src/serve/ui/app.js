// The map page of `hevpr serve`: the database's map in its own metric CRS (so the API's metres plot as
// they are), each level's tiles as a layer, and the answers to photos dropped on the page. Every request
// goes to this server.
"use strict";
(() => {
  const $ = (id) => document.getElementById(id);
  const LEVEL_COLOURS = ["#e6194b", "#3cb44b", "#4363d8", "#f58231", "#911eb4", "#42d4f4", "#f032e6",
    "#bfef45", "#469990", "#9a6324", "#800000", "#000075"];
  const ANSWER_COLOURS = ["#ff7f00", "#1f78b4", "#6a3d9a", "#b15928", "#e31a1c", "#33a02c"];
  const WITHIN = "#17803d";
  const BEYOND = "#b3261e";
  // What the page holds, open to the browser test and the curious.
  const state = { map: null, tiles: null, answersLayer: null, truths: new Map(), answers: [], count: 0 };
  window.hevpr = state;

  const ll = (x, y) => L.latLng(y, x);
  const fmt = (v, d = 1) => (Number.isFinite(v) ? v.toFixed(d) : "–");

  function showError(text) {
    const p = document.createElement("p");
    p.textContent = text;
    $("errors").append(p);
  }

  async function getJson(url) {
    const res = await fetch(url, { headers: { Accept: "application/json" } });
    const body = await res.json().catch(() => null);
    if (!res.ok) {
      const err = new Error(`${url}: ${res.status} ${body?.error?.message ?? res.statusText}`);
      err.status = res.status;
      throw err;
    }
    return body;
  }

  // The tile matrix the page draws in: the map's own, else one over the mission area (no imagery).
  function frameOf(mapInfo, coverage) {
    if (mapInfo) return mapInfo.tileMatrixSets.native;
    let b = coverage.area_bounds_m;
    if (!b) {
      const xs = coverage.levels.flatMap((l) => l.centres.map((c) => c[0]));
      const ys = coverage.levels.flatMap((l) => l.centres.map((c) => c[1]));
      b = [Math.min(...xs), Math.min(...ys), Math.max(...xs), Math.max(...ys)];
    }
    return { origin_m: [b[0], b[3]], zoom0_side_m: Math.max(b[2] - b[0], b[3] - b[1], 1), native_zoom: 10 };
  }

  async function init() {
    let info, coverage, mapInfo = null;
    try {
      [info, coverage] = await Promise.all([getJson("/v1/info"), getJson("/v1/map/coverage")]);
    } catch (e) {
      $("database").textContent = "The database could not be read.";
      showError(e.message);
      return;
    }
    try {
      mapInfo = await getJson("/v1/map/info");
    } catch (e) {
      showError(`${e.message} (the map imagery is left out; coverage and answers are drawn)`);
    }
    const tiles = coverage.levels.reduce((n, l) => n + l.tiles, 0);
    $("database").textContent =
      `${info.area} · snapshot ${info.snapshot} · EPSG:${info.epsg} · ${tiles} tiles in ${coverage.levels.length} levels`;

    const t = frameOf(mapInfo, coverage);
    // Leaflet's "latitude" is the northing and its "longitude" the easting, in metres: zoom 0 puts the
    // tile matrix's one tile on 256 pixels.
    const k = 256 / t.zoom0_side_m;
    const crs = L.extend({}, L.CRS.Simple, {
      transformation: new L.Transformation(k, -t.origin_m[0] * k, -k, t.origin_m[1] * k),
    });
    const maxZoom = t.native_zoom + 2;
    const map = L.map("map", { crs, minZoom: 0, maxZoom, zoomSnap: 1 });
    state.map = map;
    map.attributionControl.setPrefix('<a href="/ui/licenses.txt">Leaflet</a>');
    const e = mapInfo ? mapInfo.extent_m : coverage.area_bounds_m ?? [t.origin_m[0], t.origin_m[1] - t.zoom0_side_m,
      t.origin_m[0] + t.zoom0_side_m, t.origin_m[1]];
    const extent = L.latLngBounds(ll(e[0], e[1]), ll(e[2], e[3]));
    map.fitBounds(extent);

    const overlays = {};
    if (mapInfo) {
      state.tiles = L.tileLayer("/v1/map/tiles/native/{z}/{x}/{y}", {
        tileSize: 256, minZoom: 0, maxZoom, maxNativeZoom: t.native_zoom, bounds: extent, keepBuffer: 1,
        attribution: `map: ${mapInfo.from}`,
      }).addTo(map);
      overlays["Map imagery"] = state.tiles;
    }
    const a = coverage.area_bounds_m;
    if (a) {
      overlays["Mission area"] = L.rectangle([ll(a[0], a[1]), ll(a[2], a[3])], {
        color: "#ffcf4a", weight: 2, fill: false, interactive: false, className: "hevpr-area",
      }).addTo(map);
    }
    coverage.levels.forEach((lv, i) => {
      const half = lv.footprint_m / 2;
      const colour = LEVEL_COLOURS[i % LEVEL_COLOURS.length];
      const rects = lv.centres.map(([x, y]) => L.rectangle([ll(x - half, y - half), ll(x + half, y + half)], {
        color: colour, weight: 1, fillOpacity: 0.04, interactive: false,
        className: `hevpr-level hevpr-level-${lv.level}`,
      }));
      overlays[`Level ${Math.round(lv.height_m)} m: ${lv.tiles} tiles`] = L.layerGroup(rects);
    });
    state.answersLayer = L.featureGroup().addTo(map);
    overlays["Answers"] = state.answersLayer;
    L.control.layers(null, overlays, { collapsed: false, position: "topright" }).addTo(map);
    L.control.scale({ metric: true, imperial: false, maxWidth: 160 }).addTo(map);

    $("opacity").addEventListener("input", (ev) => state.tiles?.setOpacity(Number(ev.target.value)));
    $("threshold").addEventListener("change", () => state.answers.forEach(render));
    wireDrops();
    document.body.dataset.ready = "true";
  }

  function wireDrops() {
    const drop = $("drop");
    const over = (on) => (ev) => {
      ev.preventDefault();
      drop.classList.toggle("over", on);
    };
    document.addEventListener("dragenter", over(true));
    document.addEventListener("dragover", over(true));
    document.addEventListener("dragleave", over(false));
    document.addEventListener("drop", (ev) => {
      over(false)(ev);
      handleFiles([...ev.dataTransfer.files]);
    });
    $("files").addEventListener("change", (ev) => {
      handleFiles([...ev.target.files]);
      ev.target.value = "";
    });
  }

  // A CSV of true positions: a column naming the image, and x, y (the database's CRS) or lon, lat.
  function readTruths(text, name) {
    const rows = text.split(/\r?\n/).filter((l) => l.trim() !== "").map((l) => l.split(",").map((c) =>
      c.trim().replace(/^"(.*)"$/, "$1")));
    if (rows.length < 2) throw new Error("no rows under the header");
    const head = rows[0].map((h) => h.toLowerCase());
    const col = (...names) => names.map((n) => head.indexOf(n)).find((i) => i >= 0);
    const image = col("image", "name", "file", "filename");
    const [x, y, lon, lat] = [col("x", "x_m", "easting"), col("y", "y_m", "northing"), col("lon", "longitude"),
      col("lat", "latitude")];
    if (image === undefined) throw new Error("no image column (image, name or file)");
    if ((x === undefined || y === undefined) && (lon === undefined || lat === undefined)) {
      throw new Error("no position columns: x and y, or lon and lat");
    }
    let read = 0;
    for (const r of rows.slice(1)) {
      const base = r[image].split(/[\\/]/).pop();
      const p = x !== undefined && y !== undefined ? { x: Number(r[x]), y: Number(r[y]) }
        : { lon: Number(r[lon]), lat: Number(r[lat]) };
      if (Object.values(p).every(Number.isFinite)) {
        state.truths.set(base, p);
        read += 1;
      }
    }
    if (read === 0) throw new Error("no row has a numeric position");
  }

  async function handleFiles(files) {
    const isCsv = (f) => /\.csv$/i.test(f.name) || f.type === "text/csv";
    for (const f of files.filter(isCsv)) {
      try {
        readTruths(await f.text(), f.name);
      } catch (e) {
        showError(`${f.name}: ${e.message}`);
      }
    }
    // Numbered in the order given, whatever order the answers come back in.
    await Promise.all(files.filter((f) => !isCsv(f)).map((f) => locate(f, ++state.count)));
  }

  async function locate(file, n) {
    const li = document.createElement("li");
    li.dataset.photo = String(n);
    li.textContent = `${file.name}: locating…`;
    $("answers").append(li);
    const q = new URLSearchParams({ top: $("top").value, refine: $("refine").value });
    if ($("heading").value === "unknown") q.set("heading", "unknown");
    const truth = state.truths.get(file.name);
    if (truth && "x" in truth) {
      q.set("truth_x", truth.x);
      q.set("truth_y", truth.y);
    } else if (truth) {
      q.set("truth_lon", truth.lon);
      q.set("truth_lat", truth.lat);
    }
    let res, body;
    try {
      res = await fetch(`/v1/locate?${q}`, {
        method: "POST", body: file, headers: { "Content-Type": file.type || "application/octet-stream" },
      });
      body = await res.json().catch(() => null);
    } catch (e) {
      li.remove();
      showError(`${file.name}: the server did not answer (${e.message})`);
      return;
    }
    if (!res.ok) {
      li.remove();
      showError(`${file.name}: ${res.status} ${body?.error?.message ?? res.statusText}`);
      return;
    }
    const entry = { n, name: file.name, answer: body, li, group: L.featureGroup().addTo(state.answersLayer) };
    state.answers.push(entry);
    render(entry);
  }

  function light(entry, on) {
    entry.li.classList.toggle("lit", on);
    entry.group.eachLayer((l) => l.setStyle?.({ weight: (l.options.baseWeight ?? 2) + (on ? 2 : 0) }));
  }

  // Draws one answer on the map and in the list: its footprint at the answered position and heading, its
  // hits' footprints (green or red against the true position when there is one), the refined position
  // with its confidence, and the truth.
  function render(entry) {
    const { n, answer: a, group, li } = entry;
    group.clearLayers();
    const colour = ANSWER_COLOURS[(n - 1) % ANSWER_COLOURS.length];
    const threshold = Number($("threshold").value) || 100;
    const truth = a.truth && a.truth.inside_area ? a.truth : null;
    const add = (layer, weight) => {
      layer.options.baseWeight = weight;
      layer.on("mouseover", () => light(entry, true)).on("mouseout", () => light(entry, false));
      group.addLayer(layer);
      return layer;
    };
    a.hits.forEach((h, i) => {
      const [w, s, e, nn] = h.footprint.bbox;
      const ok = truth ? truth.hit_errors_m[i] <= threshold : null;
      const weight = i === 0 ? 3 : 1.5;
      add(L.rectangle([ll(w, s), ll(e, nn)], {
        color: ok === null ? colour : ok ? WITHIN : BEYOND, weight, fill: false, dashArray: i === 0 ? null : "5 4",
        className: `hevpr-hit hevpr-photo-${n} hevpr-rank-${i + 1}`,
      }), weight).bindTooltip(`#${n} hit ${i + 1}: level ${Math.round(h.height_m)} m, score ${h.score.toFixed(3)}`,
        { sticky: true });
    });
    const p = a.position;
    const placed = Number.isFinite(p.x_m) && Number.isFinite(p.y_m);
    if (placed && a.footprint.length >= 3) {
      add(L.polygon(a.footprint.map(([x, y]) => ll(x, y)), {
        color: colour, weight: 2, fillColor: colour, fillOpacity: 0.3, className: `hevpr-footprint hevpr-photo-${n}`,
      }), 2).bindTooltip(`#${n} ${entry.name}`, { sticky: true });
    }
    if (placed && a.refined) {
      add(L.circle(ll(p.x_m, p.y_m), {
        radius: 25, color: colour, weight: 2, fillOpacity: 0.15, className: `hevpr-refined hevpr-photo-${n}`,
      }), 2).bindTooltip(`#${n} refined: confidence ${fmt(a.confidence, 2)} of lying within 25 m`);
    }
    if (truth) {
      const at = ll(truth.x, truth.y);
      add(L.circleMarker(at, {
        radius: 5, color: "#000", weight: 2, fillColor: "#fff", fillOpacity: 1, className: `hevpr-truth hevpr-photo-${n}`,
      }), 2).bindTooltip(`#${n} truth (${truth.source})`);
      if (placed) {
        add(L.polyline([ll(p.x_m, p.y_m), at], { color: "#000", weight: 1, dashArray: "2 3", interactive: false }), 1);
      }
    }
    describe(entry, colour, truth, threshold);
  }

  function describe(entry, colour, truth, threshold) {
    const { n, answer: a, li } = entry;
    const line = (text, cls) => {
      const d = document.createElement("div");
      d.textContent = text;
      if (cls) d.className = cls;
      return d;
    };
    li.replaceChildren();
    li.style.setProperty("--colour", colour);
    li.append(line(`#${n} ${entry.name}`, "name"));
    const p = a.position;
    const heading = a.heading.deg === null ? "heading unknown" : `heading ${fmt(a.heading.deg, 0)}° (${a.heading.source})`;
    li.append(line(`x ${fmt(p.x_m)}, y ${fmt(p.y_m)} (EPSG:${p.epsg}) · ${heading} · height ${fmt(a.height_m, 0)} m`));
    li.append(line(a.refined
      ? `refined: confidence ${fmt(a.confidence, 2)} within 25 m (${a.inliers} inliers of ${a.matches} matches)`
      : `not refined: ${a.reason ?? "retrieval only"}`));
    if (a.truth) li.append(line(a.truth.said, "error-m"));
    const hits = document.createElement("ol");
    a.hits.forEach((h, i) => {
      const e = truth ? truth.hit_errors_m[i] : null;
      const item = line(`level ${Math.round(h.height_m)} m, score ${h.score.toFixed(3)}${e === null ? "" : `, ${fmt(e, 0)} m`}`,
        e === null ? "" : e <= threshold ? "within" : "beyond");
      const el = document.createElement("li");
      el.append(...item.childNodes);
      el.className = item.className;
      hits.append(el);
    });
    li.append(hits);
    li.onmouseenter = () => light(entry, true);
    li.onmouseleave = () => light(entry, false);
  }

  document.addEventListener("DOMContentLoaded", init);
})();
