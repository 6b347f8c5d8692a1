//! The bad-input suite: hostile but realistic input on the command line, each case run in the same
//! folder, checked for its exit status, one `hevpr: ` line that says what is wrong, no panic, and no
//! leftover: the whole folder (inputs, the database, outputs) is byte-identical before and after a
//! refused run. It ends by printing the counts that benches/README.md's reliability section quotes.

use crate::common::*;
use gdal::raster::Buffer;
use gdal::{Dataset, DriverManager};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;

/// Every file and folder under `dir` with its bytes (None for a folder).
fn tree(dir: &Path) -> BTreeMap<PathBuf, Option<Vec<u8>>> {
    fn walk(base: &Path, d: &Path, out: &mut BTreeMap<PathBuf, Option<Vec<u8>>>) {
        for e in std::fs::read_dir(d).unwrap() {
            let p = e.unwrap().path();
            let rel = p.strip_prefix(base).unwrap().to_path_buf();
            if p.is_dir() {
                out.insert(rel, None);
                walk(base, &p, out);
            } else {
                out.insert(rel, Some(std::fs::read(&p).unwrap()));
            }
        }
    }
    let mut out = BTreeMap::new();
    walk(dir, dir, &mut out);
    out
}

fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap() {
        let p = e.unwrap().path();
        let t = to.join(p.file_name().unwrap());
        if p.is_dir() {
            copy_dir(&p, &t);
        } else {
            std::fs::copy(&p, &t).unwrap();
        }
    }
}

fn in_dir(dir: &Path, args: &[&str]) -> std::process::Output {
    Command::new(bin()).args(args).current_dir(dir).output().unwrap()
}

/// The suite's running counts.
#[derive(Default)]
struct Suite {
    cases: usize,
    panics: usize,
    leftovers: Vec<String>,
    failures: Vec<String>,
}

impl Suite {
    /// Runs `hevpr args` in `dir`; it must exit with `code`, say `expect` on one `hevpr: ` line of
    /// stderr (or on stdout for exit 1 of `weights inspect`), not panic, and leave `dir` as it was.
    fn refuse(&mut self, dir: &Path, args: &[&str], code: i32, expect: &str) {
        self.cases += 1;
        let before = tree(dir);
        let out = in_dir(dir, args);
        let stderr = String::from_utf8_lossy(&out.stderr).into_owned();
        let stdout = String::from_utf8_lossy(&out.stdout).into_owned();
        let case = format!("hevpr {}", args.join(" "));
        if stderr.contains("panicked") {
            self.panics += 1;
        }
        let first = stderr.lines().next().unwrap_or_default();
        let said = first.contains(expect) || (code == 1 && stdout.contains(expect));
        if out.status.code() != Some(code) || !said || (code == 2 && !first.starts_with("hevpr: ")) {
            self.failures.push(format!(
                "{case}: exit {:?} (want {code}), expected {expect:?} in: {stderr}{stdout}",
                out.status.code()
            ));
        }
        if code == 2 && (stderr.lines().count() != 1 || stderr.contains(".partial")) {
            self.failures
                .push(format!("{case}: not one line naming the user's paths: {stderr}"));
        }
        let after = tree(dir);
        if after != before {
            let changed: Vec<_> = after
                .keys()
                .chain(before.keys())
                .filter(|k| after.get(*k) != before.get(*k))
                .map(|k| k.display().to_string())
                .collect();
            self.leftovers.push(format!("{case}: {changed:?}"));
        }
    }
}

/// A GeoTIFF made from the sample by `edit` (geotransform and bands), written to `path`.
fn sample_variant(path: &Path, edit: impl Fn(&mut Dataset)) {
    let src = Dataset::open(sample("haiti_rgbn_5m.tif")).unwrap();
    let driver = DriverManager::get_driver_by_name("GTiff").unwrap();
    let mut ds = src
        .create_copy(&driver, path, &gdal::cpl::CslStringList::new())
        .unwrap();
    edit(&mut ds);
}

/// Sets every band's pixels in rows `rows` to 0 and declares 0 nodata.
fn blank_rows(ds: &mut Dataset, rows: std::ops::Range<usize>) {
    let (w, _) = ds.raster_size();
    for b in 1..=ds.raster_count() {
        let mut band = ds.rasterband(b).unwrap();
        band.set_no_data_value(Some(0.0)).unwrap();
        let n = rows.len();
        let mut buf = Buffer::new((w, n), vec![0u8; w * n]);
        band.write((0, rows.start as isize), (w, n), &mut buf).unwrap();
    }
}

fn shifted(ds: &mut Dataset, dx: f64, dy: f64) {
    let mut gt = ds.geo_transform().unwrap();
    gt[0] += dx;
    gt[3] += dy;
    ds.set_geo_transform(&gt).unwrap();
}

#[test]
fn bad_input_is_refused_cleanly_and_leaves_nothing() {
    let tmp = tempfile::tempdir().unwrap();
    let d = tmp.path();
    let w = tiny_weights(d);
    let (db, r) = upper_levels_db(d, &w);
    let rs = r.to_str().unwrap();
    let dbs = db.to_str().unwrap();
    let q = d.join("q");
    hevpr_ok(&[
        "synth-queries",
        rs,
        "--heights",
        "550",
        "--count",
        "2",
        "--out",
        q.to_str().unwrap(),
    ]);
    let csv = std::fs::read_to_string(d.join("q/queries.csv")).unwrap();
    let edit_csv = |name: &str, f: &dyn Fn(&str) -> String| {
        let mut lines: Vec<String> = csv.lines().map(String::from).collect();
        lines[1] = f(&lines[1]);
        std::fs::write(d.join("q").join(name), lines.join("\n") + "\n").unwrap();
        format!("q/{name}")
    };
    // image,x,y,epsg,lat,lon,height_m,yaw_deg
    let field = |line: &str, i: usize, v: &str| {
        let mut f: Vec<&str> = line.split(',').collect();
        f[i] = v;
        f.join(",")
    };
    let epsg0 = edit_csv("epsg0.csv", &|l| field(l, 3, "0"));
    let far_lat = edit_csv("far_lat.csv", &|l| field(l, 4, "48.5"));
    let bad_lat = edit_csv("bad_lat.csv", &|l| field(l, 4, "abc"));

    sample_variant(&d.join("blank.tif"), |ds| {
        let h = ds.raster_size().1;
        blank_rows(ds, 0..h)
    });
    sample_variant(&d.join("zone19.tif"), |ds| shifted(ds, 50_000.0, 0.0));
    sample_variant(&d.join("south.tif"), |ds| shifted(ds, 0.0, -3_000_000.0));
    sample_variant(&d.join("north_only.tif"), |ds| {
        let h = ds.raster_size().1;
        blank_rows(ds, h / 2..h)
    });
    let recipe_text = std::fs::read_to_string(&r).unwrap();
    let variant = |name: &str, from: &str, to: &str| {
        assert!(recipe_text.contains(from), "{from}");
        write_recipe(d, name, &recipe_text.replace(from, to));
        name.to_string()
    };
    let antarctic = variant("antarctic.toml", "crs = \"auto\"", "crs = \"EPSG:3031\"");
    let mercator = variant("mercator.toml", "crs = \"auto\"", "crs = \"EPSG:3857\"");
    std::fs::write(
        d.join("bowtie.geojson"),
        r#"{"type":"Polygon","coordinates":[[[-72.22,18.51],[-72.21,18.52],[-72.21,18.51],[-72.22,18.52],[-72.22,18.51]]]}"#,
    )
    .unwrap();
    let bowtie = variant(
        "bowtie.toml",
        "crs = \"auto\"",
        &format!("crs = \"auto\"\npolygon = \"{}\"", d.join("bowtie.geojson").display()),
    );
    let imagery_line = recipe_text
        .lines()
        .find(|l| l.starts_with("path = ") && l.contains("haiti_rgbn_5m.tif"))
        .unwrap()
        .to_string();
    let blank = variant(
        "blank.toml",
        &imagery_line,
        &format!("path = \"{}\"", d.join("blank.tif").display()),
    );
    // A weights file missing one tensor, with its header kept.
    let bytes = std::fs::read(&w).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let (_, meta) = safetensors::SafeTensors::read_metadata(&bytes).unwrap();
    let kept: Vec<(String, safetensors::tensor::TensorView)> = st
        .tensors()
        .into_iter()
        .filter(|(k, _)| k != "backbone.blocks.0.norm1.bias")
        .collect();
    let missing = safetensors::serialize(kept, meta.metadata().clone()).unwrap();
    std::fs::write(d.join("missing.safetensors"), missing).unwrap();
    // What a first build killed at its first rename leaves: resumable, not "not a database".
    std::fs::create_dir_all(d.join("killed/.build")).unwrap();
    std::fs::write(d.join("killed/.build/.journal.json.partial"), b"{").unwrap();
    std::fs::create_dir_all(d.join("empty")).unwrap();

    let mut s = Suite::default();
    let u = d.join("u");
    let us = u.to_str().unwrap();
    let fresh_copy = || {
        let _ = std::fs::remove_dir_all(&u);
        copy_dir(&db, &u);
    };
    let update_cases: &[(&[&str], &str)] = &[
        (
            &["--imagery", "blank.tif", "--replace", "haiti_rgbn_5m"],
            "no tile of any level has at least 0.9 valid pixels",
        ),
        (
            &["--imagery", "zone19.tif", "--replace", "haiti_rgbn_5m"],
            "change the CRS from EPSG:32618 to EPSG:32619",
        ),
        (&["--imagery", "zone19.tif"], "the update would"),
        (
            &["--imagery", "south.tif", "--replace", "haiti_rgbn_5m"],
            "change the CRS from EPSG:32618 to EPSG:32718",
        ),
        (
            &["--imagery", "north_only.tif", "--replace", "haiti_rgbn_5m"],
            "remove 15 of level 525 m's 20 tiles (75%, more than the 10% allowed)",
        ),
        (
            &[
                "--imagery",
                "north_only.tif",
                "--replace",
                "haiti_rgbn_5m",
                "--max-drop",
                "2",
            ],
            "\"2\" is not a share between 0 and 1",
        ),
        (&["--imagery", "nothing.tif"], "nothing.tif"),
        (&["--imagery", "blank.tif", "--replace", "nosuch"], "--replace"),
    ];
    for (extra, expect) in update_cases {
        fresh_copy();
        let mut args = vec!["update", us, "-q"];
        args.extend_from_slice(extra);
        let kept = expect.starts_with("remove");
        if kept {
            // Refused after encoding: the journal and its shards stay for an accepting rerun, named
            // as such; the live snapshot and everything else are unchanged.
            let before = tree(&u);
            let out = in_dir(d, &args);
            let err = String::from_utf8_lossy(&out.stderr);
            assert_eq!(out.status.code(), Some(2), "{err}");
            assert!(err.contains(expect) && err.contains("kept for a rerun"), "{err}");
            assert!(err.contains("--allow-changes"), "{err}");
            let after = tree(&u);
            for (k, v) in &before {
                assert_eq!(after.get(k), Some(v), "{} changed", k.display());
            }
            assert!(!u.join("recipes").exists());
            s.cases += 1;
            let mut accept = args.clone();
            accept.push("--allow-changes");
            assert!(in_dir(d, &accept).status.success());
            let m = hevpr::database::Manifest::load(&u).unwrap();
            assert_eq!((m.snapshot, m.levels[0].tiles), (2, 5));
        } else {
            s.refuse(d, &args, 2, expect);
        }
    }
    let _ = std::fs::remove_dir_all(&u);
    let cases: &[(&[&str], i32, &str)] = &[
        // Argument errors: one line with the usage.
        (
            &["build"],
            2,
            "required arguments were not provided: <RECIPE> (usage: hevpr build <RECIPE>",
        ),
        (
            &["query", dbs, "x.jpg", "--top", "x"],
            2,
            "invalid value 'x' for '--top",
        ),
        (&["bogus"], 2, "unrecognized subcommand 'bogus'"),
        (&["plan", rs, "--nope"], 2, "unexpected argument '--nope'"),
        (
            &["eval", dbs, "q/queries.csv", "--heading", "sideways"],
            2,
            "possible values: known, unknown",
        ),
        // Query sets.
        (
            &["eval", dbs, &epsg0, "--out", "rep"],
            2,
            "epsg0.csv: line 2: epsg: \"0\" is not a known EPSG code",
        ),
        (
            &["eval", dbs, &far_lat, "--out", "rep"],
            2,
            "far_lat.csv: line 2: lat 48.5",
        ),
        (
            &["eval", dbs, &bad_lat, "--out", "rep"],
            2,
            "bad_lat.csv: line 2: lat: \"abc\" is not a number",
        ),
        (
            &["eval", "nodb", "q/queries.csv", "--out", "rep"],
            2,
            "nodb/manifest.json",
        ),
        (
            &["eval", dbs, "q/queries.csv", "--out", "/proc/rep"],
            2,
            "/proc/rep: cannot create",
        ),
        // Weights.
        (
            &["weights", "inspect", "missing.safetensors"],
            1,
            "backbone.blocks.0.norm1.bias",
        ),
        (
            &[
                "weights",
                "import",
                "--backbone",
                "nothing.pth",
                "--out",
                "w.safetensors",
            ],
            2,
            "nothing.pth",
        ),
        (
            &[
                "weights",
                "export-branches",
                w.to_str().unwrap(),
                "--out",
                "/proc/b.safetensors",
            ],
            2,
            "/proc/b.safetensors: cannot write",
        ),
        (
            &["query", dbs, "q/q0000.jpg", "--weights", "missing.safetensors"],
            2,
            "missing tensor backbone.blocks.0.norm1.bias",
        ),
        // Recipes: planning CRS, area polygon, imagery.
        (
            &["plan", &antarctic],
            2,
            "area.crs: EPSG:3031 stretches distances by 18",
        ),
        (
            &[
                "synth-queries",
                &antarctic,
                "--heights",
                "550",
                "--count",
                "2",
                "--out",
                "as",
            ],
            2,
            "antarctic.toml: area.crs: EPSG:3031 stretches",
        ),
        (&["plan", &mercator], 2, "area.crs: EPSG:3857 stretches distances by 6"),
        (
            &["build", &antarctic, "--out", "adb", "-q"],
            2,
            "EPSG:3031 stretches distances",
        ),
        (
            &["plan", &bowtie],
            2,
            "bowtie.geojson: polygon 0 (counting from 0 in file order) is not valid",
        ),
        (&["plan", "nothing.toml"], 2, "nothing.toml"),
        (
            &["build", &blank, "--out", "bdb", "-q"],
            2,
            "blank.toml: no tile of any level",
        ),
        (
            &["build", &blank, "--out", "new/deeper/bdb", "-q"],
            2,
            "blank.toml: no tile of any level",
        ),
        (
            &["build", &blank, "--out", "empty", "-q"],
            2,
            "blank.toml: no tile of any level",
        ),
        (&["build", rs, "--out", "/proc/db", "-q"], 2, "/proc/db: cannot create"),
        (
            &["build", rs, "--out", "q", "-q"],
            2,
            "q: exists, is not empty and holds no manifest.json",
        ),
        (
            &["tiles", &blank, "--out", "btl", "-q"],
            2,
            "blank.toml: no tile of any level",
        ),
        (&["tiles", rs, "--out", "/proc/tl", "-q"], 2, "/proc/tl: cannot create"),
        (
            &["tiles", rs, "--out", "tl", "-q", "--levels", "999"],
            2,
            "--levels: 999 is not a level",
        ),
        (
            &[
                "synth-queries",
                &blank,
                "--heights",
                "550",
                "--count",
                "2",
                "--out",
                "bs",
            ],
            2,
            "no frame at 550 m",
        ),
        (
            &[
                "synth-queries",
                rs,
                "--heights",
                "5000",
                "--count",
                "2",
                "--out",
                "a/b/s",
            ],
            2,
            "does not fit in the mission area",
        ),
        (
            &[
                "synth-queries",
                rs,
                "--heights",
                "550",
                "--count",
                "2",
                "--out",
                "/proc/s",
            ],
            2,
            "/proc/s: cannot create",
        ),
        // Outputs whose folder is missing name the user's path, never a temporary.
        (
            &[
                "encode",
                "--weights",
                w.to_str().unwrap(),
                "q/q0000.jpg",
                "--out",
                "nodir/d.parquet",
            ],
            2,
            "nodir/d.parquet: cannot write: nodir is not a directory",
        ),
        (
            &[
                "encode",
                "--weights",
                w.to_str().unwrap(),
                "q/q0000.jpg",
                "--out",
                "/proc/d.parquet",
            ],
            2,
            "/proc/d.parquet: cannot write",
        ),
        (
            &["train", rs, "--out", "/proc/t.safetensors", "--steps", "1"],
            2,
            "/proc/t.safetensors: cannot create the run's work folder",
        ),
        (
            &["train", rs, "--out", "t.safetensors", "--holdout=-1e9,-1e9,1e9,1e9"],
            2,
            "leaves no training ground",
        ),
        // Databases and serving.
        (&["query", dbs, "nothing.jpg"], 1, "nothing.jpg"),
        (&["rollback", dbs, "--to", "7"], 2, "holds no snapshot 7"),
        (&["serve", "nodb"], 2, "nodb/manifest.json"),
        (
            &["serve", dbs, "--addr", "999.1.1.1:80"],
            2,
            "invalid value '999.1.1.1:80'",
        ),
    ];
    for (args, code, expect) in cases {
        s.refuse(d, args, *code, expect);
    }

    // A folder a killed first build left, holding only hevpr's journal temporary, resumes.
    assert!(in_dir(d, &["build", rs, "--out", "killed", "-q"]).status.success());
    assert!(d.join("killed/manifest.json").exists() && !d.join("killed/.build").exists());

    println!(
        "bad-input suite: {} cases, {} panics, {} leftovers, {} failures",
        s.cases,
        s.panics,
        s.leftovers.len(),
        s.failures.len()
    );
    assert!(s.failures.is_empty(), "{}", s.failures.join("\n"));
    assert!(s.leftovers.is_empty(), "leftovers:\n{}", s.leftovers.join("\n"));
    assert_eq!(s.panics, 0);
}
