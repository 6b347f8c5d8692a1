//! `hevpr weights`: import encoder weights from other layouts into the project's file, and inspect files.

use super::common::choice;
use super::CliResult;
use clap::{Args, Subcommand, ValueEnum};
use hevpr::encoder::weights::import::{config_of, read_any, ImportOptions};
use hevpr::encoder::weights::{self, Format};
use std::path::PathBuf;
use std::process::ExitCode;

/// Import, convert and inspect encoder weights.
#[derive(Args, Debug)]
pub struct WeightsArgs {
    #[command(subcommand)]
    pub command: WeightsCommand,
}

#[derive(Subcommand, Debug)]
pub enum WeightsCommand {
    Import(ImportArgs),
    Inspect(InspectArgs),
    ExportBranches(ExportArgs),
}

/// Write a weights file's branch and head tensors (f16) with its provenance: the part `hevpr train`
/// changes, to ship and to combine with a backbone again (`import --branches`).
///
/// Example: hevpr weights export-branches trained.safetensors --out models/trained/branches.safetensors
#[derive(Args, Debug)]
pub struct ExportArgs {
    /// A project weights file.
    pub file: PathBuf,
    #[arg(long)]
    pub out: PathBuf,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum Switch {
    On,
    Off,
}

/// Convert weights into the project's safetensors file (plus OUT.json); branch and head tensors that no
/// input provides are initialised as the authors do, from --seed.
///
/// Example: hevpr weights import --backbone dinov2_vitb14_pretrain.pth --vpr-ckpt vpr.ckpt --out models/vitb.safetensors
#[derive(Args, Debug)]
pub struct ImportArgs {
    /// Backbone weights: Meta's .pth, Hugging Face safetensors, a Dinov2 ONNX export, a project file or a
    /// Lightning .ckpt.
    #[arg(long)]
    pub backbone: PathBuf,
    /// Format of --backbone (default: from the file).
    #[arg(long, value_parser = choice::<Format>())]
    pub format: Option<Format>,
    /// The authors' Lightning checkpoint of the height branch (adapters + GeM head).
    #[arg(long)]
    pub he_ckpt: Option<PathBuf>,
    /// The authors' Lightning checkpoint of the place branch (adapters + SALAD head).
    #[arg(long)]
    pub vpr_ckpt: Option<PathBuf>,
    /// Trained branches and heads from `hevpr weights export-branches`.
    #[arg(long)]
    pub branches: Option<PathBuf>,
    /// Seed of the initialised tensors.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Input side in pixels the model runs at.
    #[arg(long, default_value_t = 224)]
    pub image_size: usize,
    /// Attention heads, for a backbone width that matches no preset.
    #[arg(long)]
    pub heads: Option<usize>,
    /// Centre mask in the height branch (default: on when --he-ckpt is given, as the authors trained; else off).
    #[arg(long, value_enum)]
    pub he_centre_mask: Option<Switch>,
    /// Centre mask in the place branch (default: on).
    #[arg(long, value_enum)]
    pub vpr_centre_mask: Option<Switch>,
    /// The project weights file to write.
    #[arg(long)]
    pub out: PathBuf,
}

/// List a weights file's tensors and check that the encoder finds all it needs.
///
/// Example: hevpr weights inspect models/default.safetensors
#[derive(Args, Debug)]
pub struct InspectArgs {
    pub file: PathBuf,
    /// Format (default: from the file).
    #[arg(long, value_parser = choice::<Format>())]
    pub format: Option<Format>,
    /// Attention heads, for a backbone width that matches no preset.
    #[arg(long)]
    pub heads: Option<usize>,
    /// Print as JSON.
    #[arg(long)]
    pub json: bool,
}

pub fn run(args: WeightsArgs) -> CliResult {
    match args.command {
        WeightsCommand::Import(a) => import(a),
        WeightsCommand::Inspect(a) => inspect(a),
        WeightsCommand::ExportBranches(a) => {
            let n = hevpr::encoder::weights::import::export_branches(&a.file, &a.out)?;
            let size = std::fs::metadata(&a.out).map(|m| m.len()).unwrap_or(0);
            println!(
                "wrote {} ({n} tensors, f16, {:.1} MB)",
                a.out.display(),
                size as f64 / 1e6
            );
            Ok(ExitCode::SUCCESS)
        }
    }
}

fn import(a: ImportArgs) -> CliResult {
    let w = hevpr::encoder::weights::import::import(&ImportOptions {
        backbone: a.backbone.clone(),
        format: a.format,
        he_ckpt: a.he_ckpt.clone(),
        vpr_ckpt: a.vpr_ckpt.clone(),
        branches: a.branches.clone(),
        seed: a.seed,
        image_size: a.image_size,
        heads: a.heads,
        he_centre_mask: a.he_centre_mask.map(|s| s == Switch::On),
        vpr_centre_mask: a.vpr_centre_mask.map(|s| s == Switch::On),
    })?;
    let sha = weights::save(&a.out, &w)?;
    println!(
        "wrote {} (sha256 {sha}) and {}",
        a.out.display(),
        weights::sidecar_path(&a.out).display()
    );
    Ok(ExitCode::SUCCESS)
}

fn inspect(a: InspectArgs) -> CliResult {
    let format = match a.format {
        Some(f) => f,
        None => Format::detect(&a.file)?,
    };
    let tensors = read_any(&a.file, format, "he")?;
    let cfg = config_of(&a.file, format, &tensors, a.heads)?;
    let expected = weights::expected_tensors(&cfg);
    let identity = match format {
        Format::Native => Some(weights::read_header(&a.file)?.0.identity),
        _ => None,
    };
    let mut rows = Vec::new();
    let mut problems = 0;
    for (name, shape) in &expected {
        if format != Format::Native && !name.starts_with("backbone.") && !tensors.contains_key(name) {
            continue;
        }
        let status = match tensors.get(name) {
            None => "missing".to_string(),
            Some(t) if t.dims() != shape.as_slice() => format!("shape {:?}, expected {shape:?}", t.dims()),
            Some(_) => "ok".to_string(),
        };
        if status != "ok" {
            problems += 1;
        }
        let dtype = tensors
            .get(name)
            .map(|t| format!("{:?}", t.dtype()))
            .unwrap_or_default();
        rows.push(serde_json::json!({"name": name, "shape": shape, "dtype": dtype, "status": status}));
    }
    if a.json {
        let out = serde_json::json!({"file": a.file, "format": format, "config": cfg, "identity": identity, "tensors": rows, "problems": problems});
        println!("{}", serde_json::to_string_pretty(&out)?);
    } else {
        println!(
            "{} [{format:?}] {} (hidden {}, depth {}, heads {})",
            a.file.display(),
            cfg.architecture,
            cfg.hidden,
            cfg.depth,
            cfg.heads
        );
        if let Some(id) = &identity {
            println!("source   {}", id.source);
            if let Some(t) = &id.training {
                let loss = |l: Option<f32>| l.map_or("-".into(), |v| format!("{v:.4}"));
                println!(
                    "trained  by hevpr {} train: {} branch(es), {} steps of {} x {}, lr {}, seed {}, heading {}, holdout {} (guard {:.0} m), final loss place {} height {}, recipe sha256 {}",
                    t.hevpr_version, t.branch, t.steps, t.places_per_batch, t.views, t.lr, t.seed, t.heading,
                    t.holdout, t.guard_m, loss(t.final_place_loss), loss(t.final_height_loss), t.recipe_sha256
                );
            }
        }
        for r in &rows {
            println!(
                "{:<64} {:<18} {:<5} {}",
                r["name"].as_str().unwrap_or(""),
                r["shape"].to_string(),
                r["dtype"].as_str().unwrap_or(""),
                r["status"].as_str().unwrap_or("")
            );
        }
        println!("{} tensors checked, {problems} problem(s)", rows.len());
    }
    Ok(if problems == 0 {
        ExitCode::SUCCESS
    } else {
        ExitCode::from(1)
    })
}
