//! Helpers shared by the integration tests: the binary, the samples and recipe files in temp dirs.
#![allow(dead_code)]

use std::io::{BufRead, BufReader, Read};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};

pub fn bin() -> PathBuf {
    PathBuf::from(env!("CARGO_BIN_EXE_hevpr"))
}

pub fn sample(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("samples").join(name)
}

/// Runs `hevpr` with `args`; returns the output.
pub fn hevpr<S: AsRef<std::ffi::OsStr> + std::fmt::Debug>(args: &[S]) -> Output {
    Command::new(bin()).args(args).output().expect("run hevpr")
}

/// Runs `hevpr` and asserts success, returning stdout.
pub fn hevpr_ok<S: AsRef<std::ffi::OsStr> + std::fmt::Debug>(args: &[S]) -> String {
    let out = hevpr(args);
    assert!(
        out.status.success(),
        "hevpr {:?} failed: {}\n{}",
        args,
        String::from_utf8_lossy(&out.stderr),
        String::from_utf8_lossy(&out.stdout)
    );
    String::from_utf8(out.stdout).unwrap()
}

/// Runs `hevpr`, asserts it fails cleanly (exit 2, one `hevpr:` line, no panic), and returns stderr.
pub fn hevpr_err<S: AsRef<std::ffi::OsStr> + std::fmt::Debug>(args: &[S]) -> String {
    let out = hevpr(args);
    let stderr = String::from_utf8_lossy(&out.stderr).into_owned();
    assert_eq!(
        out.status.code(),
        Some(2),
        "hevpr {args:?} should fail with exit 2: {stderr}"
    );
    assert!(!stderr.contains("panicked"), "panic: {stderr}");
    assert!(stderr.starts_with("hevpr: "), "error line: {stderr}");
    stderr
}

/// Writes a recipe into `dir` and returns its path.
pub fn write_recipe(dir: &Path, name: &str, text: &str) -> PathBuf {
    let p = dir.join(name);
    std::fs::write(&p, text).unwrap();
    p
}

/// A recipe on one image, with a camera whose square footprint equals the height (focal = 1000 px), and
/// no self-check.
pub fn recipe_text(image: &Path, levels: (f64, f64, f64), tiles: &str) -> String {
    format!(
        r#"[area]
name = "t"
[[imagery]]
path = "{}"
[self_check]
photos = 0
[camera]
width_px = 1000
height_px = 1000
focal_px = 1000
[levels]
min_height_m = {}
max_height_m = {}
interval_m = {}
[tiles]
{}
"#,
        image.display(),
        levels.0,
        levels.1,
        levels.2,
        tiles
    )
}

/// Decodes an RGB PNG.
pub fn png_rgb(path: &Path) -> (u32, Vec<u8>) {
    let img = image::open(path)
        .unwrap_or_else(|e| panic!("{}: {e}", path.display()))
        .to_rgb8();
    (img.width(), img.into_raw())
}

/// A tiny encoder made from the committed fixture by `hevpr weights import` (48 wide, 112 px input).
pub fn tiny_weights(dir: &Path) -> PathBuf {
    tiny_weights_seeded(dir, 0)
}

/// [`tiny_weights`] with its branches and heads initialised from `seed`: another encoder of the same
/// sizes for every seed, written as `tiny-<seed>.safetensors` (`tiny.safetensors` for seed 0).
pub fn tiny_weights_seeded(dir: &Path, seed: u64) -> PathBuf {
    let out = dir.join(if seed == 0 {
        "tiny.safetensors".to_string()
    } else {
        format!("tiny-{seed}.safetensors")
    });
    hevpr_ok(&import_tiny(&[
        "--image-size",
        "112",
        "--seed",
        &seed.to_string(),
        "--out",
        out.to_str().unwrap(),
    ]));
    out
}

/// `hevpr weights import` of the tiny random backbone (tests/fixtures/encoder/tiny_meta.pth, 48 wide) with
/// 4 heads, followed by `rest`: the arguments every tiny import shares.
pub fn import_tiny(rest: &[&str]) -> Vec<String> {
    let pth = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/encoder/tiny_meta.pth");
    let head = ["weights", "import", "--backbone", pth.to_str().unwrap(), "--heads", "4"];
    head.iter().chain(rest).map(|a| a.to_string()).collect()
}

/// The sample recipe's tile grid, height database and self-check, and what the tests use instead: tiles a
/// side apart and 20 height windows per level, a third of the shipped counts, and no self-check (tests of
/// it turn it on), which keeps the real encoder's tests quick.
pub const SAMPLE_QUICK: [(&str, &str); 3] = [
    ("stride_m = 125", "stride_fraction = 1.0"),
    ("samples_per_level = 60", "samples_per_level = 20"),
    ("photos = 200", "photos = 0"),
];

/// recipes/sample.toml with absolute imagery paths, `weights` as its encoder, [`SAMPLE_QUICK`] and then
/// `edits` applied.
pub fn sample_recipe(dir: &Path, weights: &Path, edits: &[(&str, &str)]) -> PathBuf {
    let mut text = std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("recipes/sample.toml"))
        .unwrap()
        .replace("../samples/", &format!("{}/", sample("").display()))
        .replace("weights = \"default\"", &format!("weights = \"{}\"", weights.display()));
    for (from, to) in SAMPLE_QUICK.iter().chain(edits) {
        assert!(text.contains(from), "recipes/sample.toml has no {from:?}");
        text = text.replace(from, to);
    }
    write_recipe(dir, "sample.toml", &text)
}

/// The encoder's descriptors of one ground window read at 224 px.
pub fn encode_window(
    reader: &mut hevpr::imagery::TileReader,
    enc: &hevpr::encoder::Encoder,
    window: &hevpr::imagery::GroundWindow,
) -> hevpr::encoder::Descriptors {
    enc.encode_images(&[reader.read(window, 224).unwrap().to_rgb32f()], 1)
        .unwrap()
}

/// models/default.safetensors, or None (saying so) when scripts/default-model.sh has not made it.
pub fn default_model() -> Option<PathBuf> {
    let model = Path::new(env!("CARGO_MANIFEST_DIR")).join("models/default.safetensors");
    if model.exists() {
        Some(model)
    } else {
        eprintln!("models/default.safetensors is absent: run scripts/default-model.sh; skipping");
        None
    }
}

/// The recipe of the sample's 500-600 m levels (40 tiles, 3 height samples a level) with encoder
/// `weights`, written into `dir`.
pub fn upper_levels_recipe(dir: &Path, weights: &Path) -> PathBuf {
    sample_recipe(
        dir,
        weights,
        &[
            ("min_height_m = 100", "min_height_m = 500"),
            ("samples_per_level = 20", "samples_per_level = 3"),
        ],
    )
}

/// Names of the staging temporaries (`.<name>.partial`) directly in `dir`: a finished run leaves none.
pub fn partials(dir: &Path) -> Vec<String> {
    std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| hevpr::staging::is_partial(n))
        .collect()
}

/// The database `dir/db` of the sample's 500-600 m levels (40 tiles, 3 height samples a level) with
/// encoder `weights`, and its recipe.
pub fn upper_levels_db(dir: &Path, weights: &Path) -> (PathBuf, PathBuf) {
    let r = upper_levels_recipe(dir, weights);
    let db = dir.join("db");
    hevpr_ok(&["build", r.to_str().unwrap(), "--out", db.to_str().unwrap(), "-q"]);
    (db, r)
}

/// Builds `recipe` into `dir/db` and cuts its tiles into `dir/tiles`; returns both and the tile index.
pub fn build_and_cut(dir: &Path, recipe: &Path) -> (PathBuf, PathBuf, Vec<hevpr::tiles::TileRecord>) {
    let db = dir.join("db");
    hevpr_ok(&["build", recipe.to_str().unwrap(), "--out", db.to_str().unwrap(), "-q"]);
    let tiles = dir.join("tiles");
    hevpr_ok(&[
        "tiles",
        recipe.to_str().unwrap(),
        "--out",
        tiles.to_str().unwrap(),
        "-q",
    ]);
    let index = hevpr::tiles::read_tile_index(&tiles.join(hevpr::tiles::TILE_INDEX_FILE))
        .unwrap()
        .0;
    (db, tiles, index)
}

/// `hevpr serve` on a free loopback port, polling the manifest every 100 ms.
pub struct Server {
    pub base: String,
    child: Child,
    stderr: std::thread::JoinHandle<String>,
}

impl Server {
    pub fn start(db: &Path, weights: &Path, extra: &[&str]) -> Server {
        let mut child = Command::new(bin())
            .args(["serve", db.to_str().unwrap(), "--weights", weights.to_str().unwrap()])
            .args(["--addr", "127.0.0.1:0", "--poll-ms", "100"])
            .args(extra)
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap();
        let mut line = String::new();
        BufReader::new(child.stdout.take().unwrap())
            .read_line(&mut line)
            .unwrap();
        let base = line
            .split_whitespace()
            .find(|w| w.starts_with("http://"))
            .unwrap_or_else(|| panic!("no address in {line:?}"))
            .to_string();
        let mut err = child.stderr.take().unwrap();
        let stderr = std::thread::spawn(move || {
            let mut s = String::new();
            let _ = err.read_to_string(&mut s);
            s
        });
        Server { child, base, stderr }
    }

    /// Sends SIGTERM and returns the exit status and stderr.
    pub fn stop(mut self) -> (std::process::ExitStatus, String) {
        let ok = Command::new("kill")
            .args(["-TERM", &self.child.id().to_string()])
            .status()
            .unwrap();
        assert!(ok.success());
        let status = self.child.wait().unwrap();
        let err = self.stderr.join().unwrap();
        assert!(!err.contains("panicked"), "server panicked: {err}");
        (status, err)
    }
}

pub fn agent() -> ureq::Agent {
    ureq::Agent::config_builder().http_status_as_error(false).build().into()
}

/// (status, JSON body) of a response.
pub fn json(res: Result<ureq::http::Response<ureq::Body>, ureq::Error>) -> (u16, serde_json::Value) {
    let mut res = res.unwrap();
    let status = res.status().as_u16();
    let text = res.body_mut().with_config().limit(64 << 20).read_to_string().unwrap();
    let v = serde_json::from_str(&text).unwrap_or_else(|e| panic!("{status}: not JSON ({e}): {text}"));
    (status, v)
}

pub fn post(base: &str, query: &str, body: &[u8]) -> (u16, serde_json::Value) {
    json(agent().post(format!("{base}/v1/locate{query}")).send(body))
}

pub fn get(base: &str, path: &str) -> (u16, serde_json::Value) {
    json(agent().get(format!("{base}{path}")).call())
}

pub fn get_text(base: &str, path: &str) -> String {
    agent()
        .get(format!("{base}{path}"))
        .call()
        .unwrap()
        .body_mut()
        .read_to_string()
        .unwrap()
}

/// A JPEG of `img` with a DJI-style XMP packet (APP1) holding `xmp_body`.
pub fn jpeg_with_xmp(path: &Path, img: &image::RgbImage, xmp_body: &str) {
    let mut jpeg = Vec::new();
    image::codecs::jpeg::JpegEncoder::new_with_quality(&mut jpeg, 95)
        .encode_image(img)
        .unwrap();
    let mut payload = b"http://ns.adobe.com/xap/1.0/\0".to_vec();
    payload.extend(
        format!(
            "<?xpacket begin=\"\"?><x:xmpmeta xmlns:x=\"adobe:ns:meta/\"><rdf:RDF xmlns:rdf=\"http://www.w3.org/1999/02/22-rdf-syntax-ns#\"><rdf:Description xmlns:drone-dji=\"http://www.dji.com/drone-dji/1.0/\" {xmp_body}/></rdf:RDF></x:xmpmeta><?xpacket end=\"w\"?>"
        )
        .as_bytes(),
    );
    let mut out = jpeg[..2].to_vec();
    out.extend([0xFF, 0xE1]);
    out.extend(((payload.len() + 2) as u16).to_be_bytes());
    out.extend(payload);
    out.extend(&jpeg[2..]);
    std::fs::write(path, out).unwrap();
}
