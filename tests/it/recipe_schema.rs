//! schemas/recipe.schema.json and the recipe parser describe the same keys.

use hevpr::recipe::Recipe;
use serde_json::Value;
use std::path::Path;

fn schema() -> Value {
    let p = Path::new(env!("CARGO_MANIFEST_DIR")).join("schemas/recipe.schema.json");
    serde_json::from_str(&std::fs::read_to_string(p).unwrap()).unwrap()
}

fn base() -> toml::Table {
    let p = Path::new(env!("CARGO_MANIFEST_DIR")).join("recipes/sample.toml");
    std::fs::read_to_string(p).unwrap().parse().unwrap()
}

/// Keys that exclude each other: setting one removes the other from the base recipe.
const EXCLUSIVE: [(&str, &str); 3] = [
    ("focal_px", "hfov_deg"),
    ("stride_m", "stride_fraction"),
    ("bbox", "polygon"),
];

/// Keys that apply only beside another key's value: (section, key, the other key, its value).
const NEEDS: [(&str, &str, &str, &str); 1] = [("index", "lists", "kind", "ivf-pq")];

fn parse(t: &toml::Table) -> Result<Recipe, String> {
    Recipe::parse(Path::new("recipes/x.toml"), &toml::to_string(t).unwrap()).map_err(|e| e.to_string())
}

fn section<'a>(t: &'a mut toml::Table, name: &str) -> &'a mut toml::Table {
    let v = t.entry(name).or_insert(toml::Value::Table(toml::Table::new()));
    match v {
        toml::Value::Array(a) => a[0].as_table_mut().unwrap(),
        v => v.as_table_mut().unwrap(),
    }
}

#[test]
fn every_schema_key_is_accepted_with_its_example() {
    let schema = schema();
    for (name, sec) in schema["properties"].as_object().unwrap() {
        let props = sec
            .get("properties")
            .or_else(|| sec["items"].get("properties"))
            .unwrap();
        for (key, spec) in props.as_object().unwrap() {
            let example = spec
                .get("examples")
                .map(|e| e[0].clone())
                .or_else(|| (key == "method").then(|| Value::String("none".into())));
            let Some(example) = example else {
                assert!(name == "imagery", "{name}.{key} needs an example in the schema");
                continue;
            };
            let mut t = base();
            let s = section(&mut t, name);
            for (a, b) in EXCLUSIVE {
                if key == a {
                    s.remove(b);
                }
                if key == b {
                    s.remove(a);
                }
            }
            if name == "imagery" && ["low_pct", "high_pct", "min", "max", "method"].contains(&key.as_str()) {
                continue; // covered by the scaling example as a whole
            }
            for (section, k, other, value) in NEEDS {
                if name == section && key == k {
                    s.insert(other.into(), toml::Value::String(value.into()));
                }
            }
            s.insert(key.clone(), toml::Value::try_from(example).unwrap());
            parse(&t).unwrap_or_else(|e| panic!("{name}.{key}: {e}"));
        }
    }
}

#[test]
fn required_keys_agree() {
    let schema = schema();
    let top: Vec<&str> = schema["required"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_str().unwrap())
        .collect();
    for name in [
        "area",
        "imagery",
        "camera",
        "levels",
        "tiles",
        "height_database",
        "encoder",
        "self_check",
        "output",
    ] {
        let mut t = base();
        t.remove(name);
        assert_eq!(parse(&t).is_err(), top.contains(&name), "section {name}");
    }
    for (name, sec) in schema["properties"].as_object().unwrap() {
        let sec = if sec.get("items").is_some() { &sec["items"] } else { sec };
        let Some(required) = sec.get("required") else { continue };
        for key in required.as_array().unwrap() {
            let key = key.as_str().unwrap();
            let mut t = base();
            section(&mut t, name).remove(key);
            let err = parse(&t).expect_err(&format!("{name}.{key} is required"));
            assert!(err.contains(key), "{err}");
        }
    }
}

#[test]
fn parser_keys_are_all_in_the_schema() {
    let schema = schema();
    let recipe = parse(&base()).unwrap();
    let json = serde_json::to_value(&recipe).unwrap();
    for name in [
        "area",
        "camera",
        "levels",
        "tiles",
        "height_database",
        "encoder",
        "refine",
        "self_check",
        "output",
    ] {
        let props = schema["properties"][name]["properties"].as_object().unwrap();
        for key in json[name].as_object().unwrap().keys() {
            assert!(props.contains_key(key), "{name}.{key} is missing from the schema");
        }
    }
    let props = schema["properties"]["imagery"]["items"]["properties"]
        .as_object()
        .unwrap();
    for key in json["imagery"][0].as_object().unwrap().keys() {
        assert!(props.contains_key(key), "imagery.{key} is missing from the schema");
    }
}
