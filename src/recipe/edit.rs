//! The one recipe editor: a recipe's TOML with every path made absolute and `[output]` dropped, edited
//! by plain values (an EPSG code and a bounding box, a weights file, a raster added or replacing a
//! source) and written back as TOML. `hevpr update --imagery` and training's holdout databases use it.

use super::{Recipe, RecipeError};
use crate::units::Epsg;
use std::path::{Path, PathBuf};

/// A new raster for [`RecipeEdit::imagery`]: added on top of the recipe's imagery, or replacing one
/// source.
#[derive(Debug, Clone)]
pub struct ImageryEdit {
    /// The raster, absolute.
    pub path: PathBuf,
    /// The source (its name, or its file's stem) it replaces; `None` adds it on top.
    pub replace: Option<String>,
    /// Its acquisition date, YYYY-MM-DD.
    pub date: Option<String>,
}

/// A recipe's TOML being edited.
#[derive(Debug, Clone)]
pub struct RecipeEdit {
    table: toml::Table,
    /// The file the text came from, named by errors.
    origin: PathBuf,
}

fn stem(p: &str) -> String {
    Path::new(p)
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default()
}

impl RecipeEdit {
    /// The recipe `text` (read from `origin`, its relative paths resolving against `base_dir`) with every
    /// path made absolute and `[output]` dropped.
    pub fn parse(text: &str, origin: &Path, base_dir: &Path) -> Result<RecipeEdit, RecipeError> {
        let mut e = RecipeEdit {
            table: toml::Table::new(),
            origin: origin.to_path_buf(),
        };
        e.table = text.parse().map_err(|err| e.syntax(format!("{err}")))?;
        let absolute = |v: &mut toml::Value| {
            if let Some(s) = v.as_str() {
                let p = Path::new(s);
                if p.is_relative() {
                    *v = toml::Value::String(base_dir.join(p).display().to_string());
                }
            }
        };
        let t = &mut e.table;
        if let Some(p) = t.get_mut("area").and_then(|a| a.get_mut("polygon")) {
            absolute(p);
        }
        if let Some(w) = t.get_mut("encoder").and_then(|e| e.get_mut("weights")) {
            if w.as_str() != Some("default") {
                absolute(w);
            }
        }
        t.remove("output");
        for entry in e.imagery_list()?.iter_mut() {
            if let Some(p) = entry.get_mut("path") {
                absolute(p);
            }
        }
        Ok(e)
    }

    /// A loaded recipe's own text, its paths resolved against its folder.
    pub fn of(recipe: &Recipe) -> Result<RecipeEdit, RecipeError> {
        let base = std::path::absolute(&recipe.path).map_err(|e| RecipeError::Syntax {
            path: recipe.path.clone(),
            message: e.to_string(),
        })?;
        RecipeEdit::parse(&recipe.text, &recipe.path, base.parent().unwrap_or(Path::new("/")))
    }

    fn syntax(&self, message: String) -> RecipeError {
        RecipeError::Syntax {
            path: self.origin.clone(),
            message,
        }
    }

    fn imagery_list(&mut self) -> Result<&mut Vec<toml::Value>, RecipeError> {
        let syntax = self.syntax("no [[imagery]]".into());
        self.table
            .get_mut("imagery")
            .and_then(|v| v.as_array_mut())
            .ok_or(syntax)
    }

    /// The mission area as the rectangle `bbox_m` (min x, min y, max x, max y) in `epsg`, in place of
    /// any polygon.
    pub fn set_area(&mut self, epsg: Epsg, bbox_m: [f64; 4]) {
        let area = self
            .table
            .entry("area")
            .or_insert(toml::Value::Table(Default::default()));
        if let Some(a) = area.as_table_mut() {
            a.remove("polygon");
            a.insert("crs".into(), epsg.to_string().into());
            a.insert(
                "bbox".into(),
                toml::Value::Array(bbox_m.iter().map(|&v| v.into()).collect()),
            );
        }
    }

    /// The encoder's weights file, absolute.
    pub fn set_weights(&mut self, weights: &Path) -> Result<(), RecipeError> {
        let abs = std::path::absolute(weights).map_err(|e| self.syntax(format!("{}: {e}", weights.display())))?;
        let encoder = self
            .table
            .entry("encoder")
            .or_insert(toml::Value::Table(Default::default()));
        if let Some(e) = encoder.as_table_mut() {
            e.insert("weights".into(), abs.display().to_string().into());
        }
        Ok(())
    }

    /// `edit`'s raster added on top of the imagery, or in place of the source it names.
    pub fn imagery(&mut self, edit: &ImageryEdit) -> Result<(), RecipeError> {
        let origin = self.origin.clone();
        let not_table = |i: usize| RecipeError::Syntax {
            path: origin.clone(),
            message: format!("imagery[{i}] is not a table"),
        };
        let list = self.imagery_list()?;
        let new_path = toml::Value::String(edit.path.display().to_string());
        let Some(name) = &edit.replace else {
            let mut entry = toml::Table::new();
            entry.insert("path".into(), new_path);
            if let Some(d) = &edit.date {
                entry.insert("date".into(), toml::Value::String(d.clone()));
            }
            entry.insert(
                "name".into(),
                toml::Value::String(stem(&edit.path.display().to_string())),
            );
            list.push(toml::Value::Table(entry));
            return Ok(());
        };
        let names: Vec<String> = list
            .iter()
            .map(|e| {
                e.get("name")
                    .and_then(|n| n.as_str())
                    .map(String::from)
                    .unwrap_or_else(|| stem(e.get("path").and_then(|p| p.as_str()).unwrap_or("")))
            })
            .collect();
        let i = names
            .iter()
            .position(|n| n == name)
            .ok_or_else(|| RecipeError::Invalid {
                path: origin.clone(),
                key: "imagery".into(),
                problem: format!("has no source named {name:?} to replace (it has {})", names.join(", ")),
            })?;
        let old = list[i].as_table_mut().ok_or_else(|| not_table(i))?;
        old.insert("path".into(), new_path);
        old.remove("date");
        if let Some(d) = &edit.date {
            old.insert("date".into(), toml::Value::String(d.clone()));
        }
        Ok(())
    }

    /// The edited recipe as TOML text.
    pub fn to_toml(&self) -> Result<String, RecipeError> {
        toml::to_string(&self.table).map_err(|e| self.syntax(e.to_string()))
    }
}
