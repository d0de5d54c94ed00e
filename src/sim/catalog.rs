//! The object catalogue (`assets/objects.toml`): TRAIN and held-out TEST templates.

use crate::config::ObjectSet;
use crate::error::{Error, Result};
use crate::sim::types::{KIND_BOX, KIND_CAPSULE, KIND_CYLINDER, KIND_SPHERE, Template};
use serde::Deserialize;
use std::path::Path;

/// The catalogue shipped in `assets/`, compiled in so the binary runs anywhere.
pub const BUILTIN: &str = include_str!("../../assets/objects.toml");

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct Entry {
    name: String,
    kind: String,
    size_min: [f32; 3],
    size_max: [f32; 3],
    color: [f32; 3],
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct File {
    train: Vec<Entry>,
    test: Vec<Entry>,
}

/// Templates of both sets in one array: TRAIN first, then TEST.
#[derive(Clone, Debug)]
pub struct Catalog {
    pub templates: Vec<Template>,
    pub names: Vec<String>,
    pub n_train: u32,
    pub n_test: u32,
}

impl Catalog {
    pub fn builtin() -> Self {
        Self::parse(BUILTIN, Path::new("assets/objects.toml")).expect("built-in catalogue is valid")
    }

    pub fn load(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
        Self::parse(&text, path)
    }

    pub fn parse(text: &str, path: &Path) -> Result<Self> {
        let bad = |message: String| Error::Config {
            path: path.to_path_buf(),
            message,
        };
        let f: File = toml::from_str(text).map_err(|e| bad(e.message().to_string()))?;
        if f.train.is_empty() || f.test.is_empty() {
            return Err(bad(
                "both [[train]] and [[test]] need at least one object".into()
            ));
        }
        let mut templates = Vec::new();
        let mut names = Vec::new();
        for e in f.train.iter().chain(f.test.iter()) {
            let kind = match e.kind.as_str() {
                "box" => KIND_BOX,
                "cylinder" => KIND_CYLINDER,
                "sphere" => KIND_SPHERE,
                "capsule" => KIND_CAPSULE,
                k => {
                    return Err(bad(format!(
                        "object `{}`: kind `{k}` (allowed: box, cylinder, sphere, capsule)",
                        e.name
                    )));
                }
            };
            let used = match kind {
                KIND_BOX => 3,
                KIND_SPHERE => 1,
                _ => 2,
            };
            for i in 0..used {
                if !(e.size_min[i] > 0.0 && e.size_min[i] <= e.size_max[i] && e.size_max[i] <= 0.1)
                {
                    return Err(bad(format!(
                        "object `{}`: size_min[{i}] = {}, size_max[{i}] = {} (allowed: 0 < min <= max <= 0.1)",
                        e.name, e.size_min[i], e.size_max[i]
                    )));
                }
            }
            if e.color.iter().any(|c| !(0.0..=1.0).contains(c)) {
                return Err(bad(format!(
                    "object `{}`: color (allowed: each in [0, 1])",
                    e.name
                )));
            }
            templates.push(Template {
                kind,
                min_a: e.size_min[0],
                min_b: e.size_min[1],
                min_c: e.size_min[2],
                max_a: e.size_max[0],
                max_b: e.size_max[1],
                max_c: e.size_max[2],
                r: e.color[0],
                g: e.color[1],
                b: e.color[2],
                _pad0: 0,
                _pad1: 0,
            });
            names.push(e.name.clone());
        }
        Ok(Catalog {
            templates,
            names,
            n_train: f.train.len() as u32,
            n_test: f.test.len() as u32,
        })
    }

    /// (offset, count) of a set in `templates`.
    pub fn range(&self, set: ObjectSet) -> (u32, u32) {
        match set {
            ObjectSet::Train => (0, self.n_train),
            ObjectSet::Test => (self.n_train, self.n_test),
        }
    }
}
