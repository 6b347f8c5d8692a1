//! `hevpr photo info`: what hevpr reads from photos' metadata, and where each value came from.

use super::common::Failures;
use super::CliResult;
use clap::{Args, Subcommand};
use hevpr::photo::{read_meta, PhotoCamera, PhotoMeta};
use std::path::PathBuf;

/// Photos' own metadata.
#[derive(Args, Debug)]
pub struct PhotoArgs {
    #[command(subcommand)]
    pub command: PhotoCommand,
}

#[derive(Subcommand, Debug)]
pub enum PhotoCommand {
    Info(InfoArgs),
}

/// Print what hevpr reads from each photo (camera, heading, tilt, height, GPS position and time) and
/// the field each value came from.
///
/// Example: hevpr photo info build/queries/q0000.jpg --json
#[derive(Args, Debug)]
pub struct InfoArgs {
    /// Photos (JPEG, PNG, TIFF).
    #[arg(required = true)]
    pub images: Vec<PathBuf>,
    /// Print JSON.
    #[arg(long)]
    pub json: bool,
}

pub fn run(a: PhotoArgs) -> CliResult {
    let PhotoCommand::Info(a) = a.command;
    let mut failures = Failures::default();
    let mut out = Vec::new();
    for path in &a.images {
        match read_meta(path) {
            Ok(m) => {
                let v = describe(&m);
                if !a.json {
                    print_text(path, &m, &v);
                }
                let mut v = v;
                v["image"] = serde_json::json!(path);
                out.push(v);
            }
            Err(e) => failures.add(path, e),
        }
    }
    if a.json {
        let j = serde_json::json!({"photos": out, "failed": failures.to_json()});
        println!("{}", serde_json::to_string_pretty(&j)?);
    }
    Ok(failures.exit_code())
}

/// What a photo says, grouped as people ask for it: camera, heading, tilt, height, position.
fn describe(m: &PhotoMeta) -> serde_json::Value {
    let camera = PhotoCamera::from_metadata(m, None).map(|c| {
        serde_json::json!({
            "focal_px": c.focal_px, "focal_source": c.focal_source, "hfov_deg": c.hfov_deg(m.width_px),
            "principal_px": [c.principal_px.0, c.principal_px.1], "principal_source": c.principal_source,
        })
    });
    let heading = m
        .heading()
        .map(|h| serde_json::json!({"deg": h.value.0, "source": h.source}));
    let tilt = m.camera.as_ref().filter(|_| m.tilt_known()).and_then(|c| {
        let a = m.attitude()?;
        Some(serde_json::json!({
            "off_nadir_deg": a.value.tilt().0, "pitch_deg": c.pitch_deg, "roll_deg": c.roll_deg,
            "convention": c.convention, "source": c.source,
        }))
    });
    let height = serde_json::json!({
        "relative_m": m.relative_altitude.as_ref().map(|r| r.value.0),
        "relative_source": m.relative_altitude.as_ref().map(|r| &r.source),
        "absolute_m": m.absolute_altitude.as_ref().map(|r| r.value.0),
        "absolute_source": m.absolute_altitude.as_ref().map(|r| &r.source),
    });
    let gps = m.gps.as_ref().map(
        |g| serde_json::json!({"lat": g.value.lat.0, "lon": g.value.lon.0, "alt_m": g.value.alt_m, "source": g.source}),
    );
    serde_json::json!({
        "width_px": m.width_px, "height_px": m.height_px, "exif_size": m.exif_size, "make": m.make, "model": m.model,
        "camera": camera, "heading": heading, "tilt": tilt, "height": height, "gps": gps, "time": m.time,
        "problems": m.problems, "metadata": m,
    })
}

fn print_text(path: &std::path::Path, m: &PhotoMeta, v: &serde_json::Value) {
    let maker = [m.make.as_deref(), m.model.as_deref()]
        .into_iter()
        .flatten()
        .collect::<Vec<_>>()
        .join(" ");
    let exif = m.exif_size.map_or(String::new(), |(w, h)| format!(" (EXIF {w} x {h})"));
    println!(
        "{}: {} x {} px{exif}{}",
        path.display(),
        m.width_px,
        m.height_px,
        if maker.is_empty() {
            String::new()
        } else {
            format!(", {maker}")
        }
    );
    let s = |v: &serde_json::Value| v.as_str().unwrap_or_default().to_string();
    let f = |v: &serde_json::Value| v.as_f64().unwrap_or(f64::NAN);
    match &v["camera"] {
        serde_json::Value::Null => println!("  camera: no focal length (the database's camera would be assumed)"),
        c => println!(
            "  camera: focal {:.1} px ({}), {:.1} deg wide; principal point {:.1}, {:.1} px ({})",
            f(&c["focal_px"]),
            s(&c["focal_source"]),
            f(&c["hfov_deg"]),
            f(&c["principal_px"][0]),
            f(&c["principal_px"][1]),
            s(&c["principal_source"])
        ),
    }
    match &v["heading"] {
        serde_json::Value::Null => println!("  heading: none"),
        h => println!("  heading: {:.1} deg ({})", f(&h["deg"]), s(&h["source"])),
    }
    match &v["tilt"] {
        serde_json::Value::Null => println!("  tilt: not recorded (taken as straight down)"),
        t => println!(
            "  tilt: {:.1} deg off straight down; pitch {}, roll {} ({})",
            f(&t["off_nadir_deg"]),
            t["pitch_deg"],
            t["roll_deg"],
            s(&t["source"])
        ),
    }
    let alt = |m: Option<&hevpr::photo::Sourced<hevpr::units::Metres>>| {
        m.map_or("none".into(), |r| format!("{:.1} m ({})", r.value.0, r.source))
    };
    println!(
        "  height: above take-off {}, above sea level {}",
        alt(m.relative_altitude.as_ref()),
        alt(m.absolute_altitude.as_ref())
    );
    match &m.gps {
        Some(g) => println!(
            "  position: {:.7}, {:.7} ({}){}",
            g.value.lat.0,
            g.value.lon.0,
            g.source,
            g.value
                .alt_m
                .map_or(String::new(), |a| format!(", {a:.1} m above sea level"))
        ),
        None => println!("  position: none"),
    }
    println!("  time: {}", m.time.as_deref().unwrap_or("none"));
    for p in &m.problems {
        println!("  problem: {p}");
    }
}
